"""A Trajectron++-style forecaster (Salzmann et al. 2020) in plain torch: detect → track →
forecast. `history` (agent states from ground truth or tracks), `model` (CVAE + dynamics),
`config`, `train`, `infer`."""
