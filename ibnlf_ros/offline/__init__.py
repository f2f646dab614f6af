"""Offline runs, no ROS: ``simulate``, the studies (``study``, ``montecarlo``, ``safety``) on one
driver (``driver``, ``draws``, ``summary``, ``progress``), the reference suite and the warm-start
measurement (``references``, ``warmstart``) and the compiled engine (``engine``)."""
