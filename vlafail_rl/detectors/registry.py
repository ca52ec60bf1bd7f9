"""The detector registry: one entry per detector, iterated by everything that lists detectors.

Collection (which transforms run live, which keys are stored), replay scoring, calibration,
evaluation, the report's tables and figures, the W&B dashboard and the CLI all ask this
registry instead of naming detectors. Adding a detector is one file (its score and, for a
live one, its TorchRL transform) plus one :func:`register_detector` call::

    register_detector(Detector(
        name="jerk", title="Jerk", kind="live", live_key="jerk_score",
        make_live=make_jerk_score,  # def make_jerk_score(ctx): return JerkScore(ctx.executed)
    ))  # or make_live="my_package.jerk:make_jerk_score" (imported when collection needs it)

Kinds:

- ``"live"``: a transform on the collector's env writes ``live_key`` into every step; the
  score is stored in each episode file under ``name``.
- ``"replay"``: computed offline on stored episodes by re-querying the policy
  (:func:`vlafail_rl.data.replay.replay_scores`); ``replay(ctx)`` returns ``[T]`` scores.
  One that is calibrated on the successful calibration episodes first (ACE's grid cell size)
  has a ``fit_from_calibration(episodes, options)`` hook; :func:`calibrate_replay` calls it
  and ``replay(ctx)`` reads the result as ``ctx.calibration[name]``.
- ``"fused"``: FAIL, the OR (online) / rank fusion (offline) of the ``fail_member`` detectors.
- ``"control"``: a reference score that is not a detector, computed from an episode's length
  alone (``control(length, horizon_queries) -> [length]``); reported beside the detectors,
  never ranked among them. The built-in ``time`` (elapsed fraction of the horizon) shows how
  much the episode length alone tells about the label.

This module is pure Python: factories import what they need when called. Collection ships
the live entries to its worker processes, so with ``workers > 1`` a live detector's
``make_live`` must be picklable (a module-level function, not a lambda).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from vlafail_rl.detectors.acc_config import ACCConfig

__all__ = [
    "Detector",
    "LiveContext",
    "calibrate_replay",
    "detector_names",
    "detectors",
    "fail_members",
    "fail_scores",
    "get_detector",
    "register_detector",
    "time_control",
    "title",
    "unregister_detector",
]

Kind = Literal["live", "replay", "fused", "control"]
_KINDS = ("live", "replay", "fused", "control")


@dataclass(frozen=True)
class LiveContext:
    """What a live detector's transform factory may use (built once per collection env).

    ``acc`` is ACC's settings at the collection's R (None: ACC's defaults at ``executed``).
    A dict in its place (the ``acc_settings`` of earlier versions: ``v_min``, ``ema``,
    ``start``) is converted with a DeprecationWarning.
    """

    executed: int
    chunk_length: int
    llmd_stats: Any = None
    acc: ACCConfig | None = None

    def __post_init__(self) -> None:
        acc = self.acc
        if isinstance(acc, dict):
            warnings.warn(
                "LiveContext's ACC settings as a dict are deprecated and will be refused in "
                "0.3; pass acc=ACCConfig(...)",
                DeprecationWarning,
                stacklevel=3,
            )
            acc = ACCConfig(self.executed, **acc)
        elif acc is None:
            acc = ACCConfig(self.executed)
        if not isinstance(acc, ACCConfig) or acc.executed != self.executed:
            raise ValueError(
                f"LiveContext.acc must be an ACCConfig at executed={self.executed}, got {acc!r}"
            )
        object.__setattr__(self, "acc", acc)

    @property
    def acc_settings(self) -> dict[str, Any]:
        """Deprecated: ACC's ``v_min``, ``ema`` and ``start`` as a dict; use :attr:`acc`."""
        warnings.warn(
            "LiveContext.acc_settings is deprecated and will be removed in 0.3; use "
            "LiveContext.acc (an ACCConfig)",
            DeprecationWarning,
            stacklevel=2,
        )
        assert self.acc is not None  # set by __post_init__
        return {"v_min": self.acc.v_min, "ema": self.acc.ema, "start": self.acc.start}


@dataclass(frozen=True)
class Detector:
    """One detector's identity and how each part of the package obtains its scores.

    Attributes:
        name: the one name of its score everywhere (episode files, score tables, metrics).
        title: its name in tables and figures.
        kind: ``"live"``, ``"replay"`` or ``"fused"`` (see the module docstring).
        order: position in tables and figures (ascending).
        color: its colour in figures.
        calibrated: gets a conformal threshold (rows in the threshold tables).
        fail_member: one of the detectors FAIL combines.
        live_key: for live detectors, the key its transform writes in a step's ``next``.
        make_live: for live detectors, ``LiveContext -> TorchRL transform``, or its import
            path ``"package.module:function"`` (resolved when a collection env is built, so
            that this pure layer never imports TorchRL; the built-ins name
            :mod:`vlafail_rl.transforms.live`).
        replay: for replay detectors, ``ReplayContext -> [T] scores`` (see
            :mod:`vlafail_rl.data.replay`).
        fit_from_calibration: for replay detectors calibrated before replay,
            ``(episodes, options) -> calibration``: from the successful calibration episodes
            (each with ``steps["chunk"]``, the executed chunks ``[T, H, D]``) and the replay
            options (e.g. ``{"ace_alpha": 0.1}``), what ``replay`` reads as
            ``ctx.calibration[name]``.
        control: for controls, ``(length, horizon_queries) -> [length] scores``.
        uses_samples: a replay detector that reads the shared sampled chunks (ACE, STAC).
        needs: optional policy capabilities it needs (e.g. ``("flow_loss",)``).
        description: one line for help texts and the docs.
    """

    name: str
    title: str
    kind: Kind
    order: int = 100
    color: str = "#7f7f7f"
    calibrated: bool = True
    fail_member: bool = False
    live_key: str | None = None
    make_live: Callable[[LiveContext], Any] | str | None = None
    replay: Callable[[Any], Any] | None = None
    fit_from_calibration: Callable[[list[Any], Mapping[str, Any]], Any] | None = None
    control: Callable[[int, int], Any] | None = None
    uses_samples: bool = False
    needs: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"a detector name must be a non-empty identifier, got {self.name!r}")
        if self.kind not in _KINDS:
            raise ValueError(f"detector kind must be one of {_KINDS}, got {self.kind!r}")
        if self.kind == "live" and (self.live_key is None or self.make_live is None):
            raise ValueError(f"live detector {self.name!r} needs live_key and make_live")
        if isinstance(self.make_live, str) and ":" not in self.make_live:
            raise ValueError(
                f"live detector {self.name!r}: make_live as a string names "
                f"'package.module:function', got {self.make_live!r}"
            )
        if self.kind == "replay" and self.replay is None:
            raise ValueError(f"replay detector {self.name!r} needs a replay function")
        if self.kind == "control" and self.control is None:
            raise ValueError(f"control {self.name!r} needs a control function")

    def live_transform(self, ctx: LiveContext) -> Any:
        """The TorchRL transform of a live detector, built by ``make_live``.

        Raises:
            ValueError: for a detector that is not live, or a ``make_live`` path that does
                not name a function.
        """
        make = self.make_live
        if self.kind != "live" or make is None:
            raise ValueError(f"detector {self.name!r} is not a live detector")
        if isinstance(make, str):
            import importlib

            module, _, attr = make.partition(":")
            try:
                make = getattr(importlib.import_module(module), attr)
            except (ImportError, AttributeError) as err:
                raise ValueError(
                    f"live detector {self.name!r}: make_live {self.make_live!r} names no "
                    f"function ({err})"
                ) from None
        return make(ctx)


_REGISTRY: dict[str, Detector] = {}


def register_detector(detector: Detector, replace: bool = False) -> Detector:
    """Adds a detector; ``replace`` allows overriding an entry of the same name."""
    _builtin()
    if detector.name in _REGISTRY and not replace:
        raise ValueError(f"a detector named {detector.name!r} is registered already")
    _REGISTRY[detector.name] = detector
    return detector


def unregister_detector(name: str) -> None:
    """Removes a detector (e.g. one a test registered)."""
    _builtin()
    _REGISTRY.pop(name, None)


def get_detector(name: str) -> Detector:
    """The entry of ``name``; the error lists the registered names."""
    _builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown detector {name!r}; registered: {', '.join(detector_names())}")
    return _REGISTRY[name]


def detectors(kind: Kind | Iterable[Kind] | None = None) -> list[Detector]:
    """Registered detectors of ``kind`` (all when None), in table order.

    Example:
        >>> [d.name for d in detectors("live")]
        ['acc', 'llmd']
        >>> [d.name for d in detectors()]
        ['ace', 'diff', 'stac', 'acc', 'llmd', 'fail']
        >>> [d.name for d in detectors("control")]
        ['time']
    """
    _builtin()
    detector_kinds = ("live", "replay", "fused")  # None: the detectors, not the controls
    kinds = set(detector_kinds if kind is None else ([kind] if isinstance(kind, str) else kind))
    return sorted((d for d in _REGISTRY.values() if d.kind in kinds), key=lambda d: d.order)


def detector_names(kind: Kind | Iterable[Kind] | None = None) -> list[str]:
    """Names of :func:`detectors` ``(kind)``."""
    return [d.name for d in detectors(kind)]


def calibrate_replay(
    names: Iterable[str], episodes: Iterable[Any], options: Mapping[str, Any]
) -> dict[str, Any]:
    """The calibration of each named replay detector that has a ``fit_from_calibration``
    hook, from the successful ones of ``episodes`` (name -> what its replay reads).

    Raises:
        ValueError: from a hook, e.g. when no episode succeeded.
    """
    chosen = [d for d in detectors("replay") if d.name in set(names) and d.fit_from_calibration]
    if not chosen:
        return {}
    good = [e for e in episodes if e.success]
    return {d.name: d.fit_from_calibration(good, options) for d in chosen}  # type: ignore[misc]


def fail_members() -> tuple[str, ...]:
    """The detectors FAIL combines, in table order (``("acc", "llmd")`` by default)."""
    return tuple(d.name for d in detectors() if d.fail_member)


def fail_scores(scores: dict[str, Any]) -> list[Any]:
    """FAIL's threshold-free score: the rank fusion of its members' per-episode scores.

    Raises:
        ValueError: naming the members without scores.
    """
    from vlafail_rl.detectors.fusion import rank_fusion

    members = fail_members()
    missing = [m for m in members if m not in scores]
    if missing:
        raise ValueError(f"scores lack FAIL's members {missing} (have {sorted(scores)})")
    return rank_fusion(*(scores[m] for m in members))


def title(name: str) -> str:
    """A detector's title (the name itself for unregistered names, e.g. ablations)."""
    _builtin()
    return _REGISTRY[name].title if name in _REGISTRY else name


# --------------------------------------------------------------------------- built-ins
def _ace_replay(ctx: Any) -> Any:
    from vlafail_rl.detectors.baselines import ace_scores

    cell = ctx.calibration.get("ace", ctx.cell_size)
    if cell is None:
        raise ValueError("ACE needs a cell size (from successful calibration episodes)")
    return ace_scores(ctx.sampled(), cell)


def _ace_calibration(episodes: list[Any], options: Mapping[str, Any]) -> Any:
    """ACE's grid cell size: ``ace_alpha`` times the range of the executed chunks of the
    successful calibration episodes (FIPER's recipe)."""
    import torch

    from vlafail_rl.detectors.baselines import ace_cell_size

    if not episodes:
        raise ValueError("ACE's cell size needs successful calibration episodes; none found")
    chunks = [e.steps["chunk"].reshape(-1, e.steps["chunk"].shape[-1]) for e in episodes]
    return ace_cell_size(torch.cat(chunks), options["ace_alpha"])


def _stac_replay(ctx: Any) -> Any:
    from vlafail_rl.detectors.baselines import stac_scores

    return stac_scores(ctx.sampled(), executed=ctx.policy.executed)


def time_control(length: int, horizon_queries: int) -> Any:
    """The Time control: after query ``k`` (0-based), the elapsed fraction of the horizon,
    ``(k + 1) / horizon_queries``; it knows nothing but how long the episode has run.

    Example:
        >>> time_control(3, 12).tolist()
        [0.08333333333333333, 0.16666666666666666, 0.25]
    """
    import numpy as np

    if horizon_queries < 1 or not 0 <= length <= horizon_queries:
        raise ValueError(f"need 0 <= length <= horizon_queries, got {length}, {horizon_queries}")
    return np.arange(1, length + 1, dtype=np.float64) / horizon_queries


def _diff_replay(ctx: Any) -> Any:
    import torch

    p = ctx.policy
    steps = ctx.batch.batch_size[0]
    t = torch.rand(steps, ctx.samples, generator=ctx.generator)
    noise = torch.randn(steps, ctx.samples, *p.noise_shape, generator=ctx.generator)
    with torch.no_grad():
        return p.flow_loss(ctx.batch, ctx.chunks, t, noise)


_BUILTIN = (
    Detector("ace", "ACE", "replay", 10, "#8c8c8c", replay=_ace_replay, uses_samples=True,
             fit_from_calibration=_ace_calibration,
             description="action-chunk entropy of sampled chunks (FIPER)"),
    Detector("diff", "Diff", "replay", 20, "#b07aa1", replay=_diff_replay, needs=("flow_loss",),
             description="flow-matching loss against the executed chunk (Diff-DAgger)"),
    Detector("stac", "STAC", "replay", 30, "#9c755f", replay=_stac_replay, uses_samples=True,
             description="MMD between consecutive steps' sampled chunks (Sentinel)"),
    Detector("acc", "ACC", "live", 40, "#f28e2b", fail_member=True, live_key="acc_score",
             make_live="vlafail_rl.transforms.live:acc_transform",
             description="action-chunk consistency"),
    Detector("llmd", "LLMD", "live", 50, "#4e79a7", fail_member=True, live_key="llmd_score",
             make_live="vlafail_rl.transforms.live:llmd_transform",
             description="last-layer Mahalanobis distance"),
    Detector("fail", "FAIL", "fused", 60, "#e15759", calibrated=False,
             description="LLMD OR ACC (online), their rank fusion (offline)"),
    Detector("time", "Time (control)", "control", 90, "#bab0ac", calibrated=False,
             control=time_control,
             description="elapsed fraction of the horizon: a length-leak control, not ranked"),
)  # fmt: skip


def _builtin() -> None:
    if not _REGISTRY:
        _REGISTRY.update({d.name: d for d in _BUILTIN})
