"""A Trajectron++-style forecaster (Salzmann et al. 2020) in plain torch: detect → track →
forecast. Map-free, closest to the original's nuScenes `int_ee` model (edge encoding,
integrator dynamics, no map) without the ego node. `history` (agent states from ground truth or tracks), `model` (CVAE + dynamics),
`config`, `train`, `infer`."""
