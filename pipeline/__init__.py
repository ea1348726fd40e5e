"""fd pipeline: nuScenes/simulated data → Parquet tables → evaluation."""

__version__ = "0.1.0"


def prepare(*args, **kwargs):
    """See `pipeline.prepare.prepare` (imported lazily: the devkit is slow to import)."""
    from pipeline.prepare import prepare as _prepare

    return _prepare(*args, **kwargs)
