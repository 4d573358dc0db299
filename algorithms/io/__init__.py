"""Reading beamline datasets and writing result artifacts (the only file I/O inside algorithms)."""
