"""`whyte-trainer evaluate`: whyte against the per-cell baselines (the paper's Fig. 3, Table I).

Modules, one job each: `options` (flags and their checks), `local_days`
(local-midnight arithmetic), `samples` (files → samples with their domain),
`baseline_params` (the baselines' parameters chosen on the training days),
`scoring` (fit every method, score the test grids), `protocols` (rotations
over days: lodo, forward, and their summary), `report` (the text tables),
`output` (`--out DIR`: JSON, snapshot, per-bin CSV, plots).
"""
