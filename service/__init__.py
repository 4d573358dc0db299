"""The HTTP service and the ``tomoseg`` command line (never imports torch at module level)."""
