"""Robustness studies: the grid runner (``bfr grid``), paper-style reports (``bfr report``) and the
efficiency profiler (``bfr profile``)."""
