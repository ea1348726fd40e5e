"""`fd prepare`: a nuScenes dataroot (real or simulated) → the Parquet tables of the table
contract (`pipeline/schemas.py`: samples, sweeps, gt_tracks, gt_boxes).

Reading goes through nuscenes-devkit (`NuScenes`, official splits). Table building is vectorised
over all annotations and sample_data records of the requested scenes; writing is per scene, one
Parquet file per table under `<out>/<table>/<scene_name>.parquet`, each written atomically.

Splits: for the official versions (`v1.0-mini`, `v1.0-trainval`, `v1.0-test`) the devkit's
`create_splits_scenes()`; for any other version the dataset carries its own split definition in
`<dataroot>/<version>/splits.json`, a JSON object mapping split name → list of scene names, e.g.
`{"train": ["scene-0001", …], "val": [...]}` (what `fd synth` writes).

Resume: a scene whose four table files exist is skipped (unless `overwrite`); an interrupted
scene is rebuilt. The settings that shape the tables are recorded in `<out>/.prepare-progress.json`
at the start and in `<out>/prepare.json` at the end; a rerun with different settings is refused
unless `overwrite`.

Modules: `config` (settings, path checks, splits, scene selection), `tables` (the four tables
built from the devkit's records, nothing written), `run` (the driver: write, resume, final check).
"""

from pipeline.prepare.config import (
    PrepareConfig,
    PrepareResult,
    load_nuscenes,
    split_definition,
)
from pipeline.prepare.run import prepare_workspace
from pipeline.prepare.tables import build_tables

__all__ = [
    "PrepareConfig",
    "PrepareResult",
    "build_tables",
    "load_nuscenes",
    "prepare_workspace",
    "split_definition",
]
