"""Studies: sweeps of rows x seeds and what their tables may claim.

`sweep` runs the cells (claimed with `claims`' locks, over processes or machines) and writes the
tables; `tables` builds and writes them from the cells (means, paired statistics of `paired`,
external rows); `paper` holds the paper's numbers and the claims a study checks against them;
`provenance` records where each cell ran.
"""
