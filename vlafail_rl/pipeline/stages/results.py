"""The stages' typed results, one frozen dataclass per stage.

Each wraps the result its stage cached (``record``, with the cache's ``"key"``): the stage
JSON files keep the layout they always had, the fields name what later stages read, and
``as_record()`` gives the dict that :func:`~vlafail_rl.pipeline.stages.run_task` returns (the
run record, the report and the W&B dashboard read that layout).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

__all__ = [
    "AccVmin",
    "Collection",
    "Demos",
    "LLMDFit",
    "LLMDFits",
    "Scores",
    "StageResult",
    "Thresholds",
    "Trained",
    "coerce",
]

T = TypeVar("T", bound="StageResult")


@dataclass(frozen=True)
class StageResult:
    """A cached stage's result: its key (what later stages depend on) and its record."""

    key: str | None
    record: dict[str, Any] = field(repr=False, compare=False)

    @classmethod
    def from_record(cls: type[T], record: dict[str, Any]) -> T:
        return cls(key=record.get("key"), record=record)  # type: ignore[call-arg]

    def as_record(self) -> dict[str, Any]:
        """The stage's result as the cache returned it (``run_task``'s layout)."""
        return self.record


@dataclass(frozen=True)
class _PathResult(StageResult):
    @property
    def path(self) -> str:
        return str(self.record["path"])


def coerce(cls: type[T], value: T | dict[str, Any]) -> T:
    """``value`` as a ``cls``: a stage result, or the record dict of one."""
    return value if isinstance(value, cls) else cls.from_record(value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Demos(_PathResult):
    """``demos``: the demonstration dataset (``path``)."""


@dataclass(frozen=True)
class Trained(StageResult):
    """``train``: the checkpoint, its fingerprint, ID success and training time."""

    @property
    def checkpoint(self) -> str:
        return str(self.record["checkpoint"])

    @property
    def fingerprint(self) -> str:
        return str(self.record["fingerprint"])


@dataclass(frozen=True)
class LLMDFit(_PathResult):
    """``llmd-seed<k>`` / ``llmd-global``: one LLMD statistics file (``path``)."""


@dataclass(frozen=True)
class LLMDFits:
    """Every LLMD fit of a task: one per ``a0*`` seed, and the global ablation's."""

    seeds: tuple[LLMDFit, ...]
    global_fit: LLMDFit | None = None

    def seed(self, s: int) -> LLMDFit:
        return self.seeds[s]

    def as_record(self) -> dict[str, Any]:
        out = {f"seed{s}": fit.as_record() for s, fit in enumerate(self.seeds)}
        if self.global_fit is not None:
            out["global"] = self.global_fit.as_record()
        return out

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> LLMDFits:
        n = sum(1 for k in record if k.startswith("seed"))
        seeds = tuple(LLMDFit.from_record(record[f"seed{s}"]) for s in range(n))
        g = record.get("global")
        return cls(seeds, None if g is None else LLMDFit.from_record(g))


@dataclass(frozen=True)
class AccVmin(StageResult):
    """``acc-vmin``: the v_min of ACC's demonstration rule (None when no setting names it;
    the stage is then not run and has no key)."""

    @property
    def v_min(self) -> float | None:
        v = self.record["v_min"]
        return None if v is None else float(v)


@dataclass(frozen=True)
class Collection(_PathResult):
    """``rollouts-*``: a stored collection (``path``) of one suite."""

    @property
    def suite(self) -> str:
        return str(self.record["suite"])


@dataclass(frozen=True)
class Thresholds(_PathResult):
    """``thresholds``: the thresholds file and how many calibration episodes set it."""

    @property
    def num_calibration(self) -> int:
        return int(self.record["num_calibration"])


@dataclass(frozen=True)
class Scores(_PathResult):
    """``scores-seed<k>``: the score table of one seed (``path``), its ACC grid and v_min."""
