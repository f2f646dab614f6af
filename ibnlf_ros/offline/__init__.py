"""Offline runs, no ROS: ``simulate``, the studies (``study``, ``montecarlo``, ``safety``) on one
driver (``driver``, ``draws``, ``summary``, ``progress``) and the compiled engine (``engine``)."""
