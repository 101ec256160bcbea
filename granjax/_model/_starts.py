"""The seed's two starting conditions, shared by sweeps, simulations and data files."""

# "uniform": beads spread equally (the seed's dots); "clustered": all in one box (crosses).
STARTS = ("uniform", "clustered")
