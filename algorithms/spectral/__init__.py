"""Spectral CT: joint multi-bin reconstruction (L-inf VTV, TNV, TV, SIRT) and SIMCAD material classification."""
