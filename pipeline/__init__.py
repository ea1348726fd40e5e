"""fd's ground and stages: table contract, io, geometry, workspace, nuScenes conversion,
simulated world and detector, formats, and the evaluator. Nothing here imports a method
(`baselines`, `futuredet`), `reports` or the application (`fd`).

Python API of `fd prepare`: `pipeline.prepare.prepare_workspace(dataroot, version, out, …)`.
"""

__version__ = "0.1.0"
