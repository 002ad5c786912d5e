"""What a sub-model declares about its parameters: name, the `Params` group holding it,
unit, valid range and default (what `make_params`, validation, io and the CLI read)."""
from __future__ import annotations

import dataclasses
from typing import Optional


@dataclasses.dataclass(frozen=True)
class Parameter:
    """A material parameter: `name` in `Params.<group>`, valid when value > low
    (low_open) or >= low; `default` None means the user must give it."""

    name: str
    group: str
    unit: str
    low: float = 0.0
    low_open: bool = False
    default: Optional[float] = None

    def range_text(self) -> str:
        return f"{'>' if self.low_open else '>='} {self.low:g}" + (f" ({self.unit})" if self.unit else "")
