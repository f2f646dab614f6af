"""The compiled C engine of the offline closed loop (``engine.c``), held to the numpy path."""
