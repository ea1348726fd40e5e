"""fd pipeline: nuScenes/simulated data → Parquet tables → evaluation.

`pipeline.prepare(...)` is the Python API of `fd prepare` (the function, not the module: the
module `pipeline.prepare` stays importable as `from pipeline.prepare import PrepareConfig`).
"""

__version__ = "0.1.0"

# Importing the submodule binds `pipeline.prepare` to the module; rebind it to the function.
# Later `import pipeline.prepare` statements find the module in sys.modules and leave it alone.
from pipeline import prepare as _prepare_module  # noqa: E402

prepare = _prepare_module.prepare

__all__ = ["__version__", "prepare"]
