"""Offline runs, no ROS: ``simulate``, the studies (``study``, ``montecarlo``, ``safety``) and
the compiled engine (``engine``)."""
