"""The benchmark's class list and K list, defined once, and `PerClass`: a setting with one
value per class, keyed by class (`decode.gate_m.car` in a config, `--set` and
`method_settings`). Ground layer: imports only `pipeline.schemas`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from pipeline.schemas import ObjectClass

CLASSES: tuple[str, ...] = tuple(c.value for c in ObjectClass)  # the benchmark's classes, in order
KS: tuple[int, ...] = (1, 5)  # the top-K every evaluation reports by default (paper: K = 1, 5)


@dataclasses.dataclass(frozen=True)
class PerClass:
    """A setting with one value per class of `CLASSES`, keyed by class (`decode.gate_m.car`
    in a config, `--set` and `method_settings`)."""

    car: float
    pedestrian: float

    def of(self, cls: str | ObjectClass) -> float:
        return getattr(self, ObjectClass(cls).value)

    def values(self, classes: Sequence[str | ObjectClass]) -> tuple[float, ...]:
        """The values of `classes`, in their order."""
        return tuple(self.of(c) for c in classes)
