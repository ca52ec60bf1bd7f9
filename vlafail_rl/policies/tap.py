"""A feature tap: the input of a named submodule, captured with a forward pre-hook.

LLMD reads the action expert's last-layer features: the input of the final linear layer that
maps each of the H action tokens to an action (or a velocity), at the first denoising call
of a chunk. Most flow-matching policies never return that tensor, but it is always the
input of one named module (``action_out_proj`` in LeRobot's pi0, pi05 and SmolVLA and in
openpi's PyTorch pi0; ``out_proj`` in :class:`~vlafail_rl.policies.mlp_flow.MLPFlowPolicy`).
:class:`FeatureTap` registers a forward pre-hook on that module while a query runs and keeps
the input of one of its calls, so any PyTorch policy can provide
:meth:`~vlafail_rl.policies.interface.ChunkedPolicy.llmd_features` without changing its code.

Which call: a sampler calls the expert (and so its final projection) once per denoising step,
``K`` times per chunk (``num_inference_steps`` = 10 in LeRobot's pi0 / pi05, ``num_steps`` =
10 in SmolVLA). The features LLMD needs are those of the call on the prior noise itself, the
paper's t = 0. Every sampler starts from the noise, so that call is the first one whatever
the direction of flow time: LeRobot and openpi run t from 1 (the noise) to 0, so their t = 1
call is the paper's t = 0 call. The tap therefore keeps the **first** call since it was
armed by default (``call=0``); ``call=k`` keeps the k-th and ``call=-1`` the last.

Arm the tap for exactly one query (one batch of chunks): as a context manager (the hook is
removed on exit, also when the query raises) or with :meth:`FeatureTap.run`, which can also
stop the query right after the kept call, so a features-only pass costs one expert call
instead of ``K``.

Example:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    >>> tap = FeatureTap(net, "2")
    >>> x = torch.randn(4, 5, 3)                     # [B, H, in]
    >>> with tap:
    ...     for _ in range(10):                      # a 10-step sampler
    ...         _ = net(x)
    >>> tap.features.shape, tap.calls
    (torch.Size([4, 5, 8]), 10)
    >>> torch.allclose(tap.features, net[1](net[0](x)))
    True
"""

from __future__ import annotations

import difflib
import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

__all__ = ["FeatureTap", "FeatureTapError", "find_module"]

logger = logging.getLogger(__name__)


class FeatureTapError(RuntimeError):
    """The tapped module did not deliver the requested features (never fired, fired too few
    times, or gave a tensor of the wrong shape)."""


class _StopQuery(Exception):
    """Raised by the hook to end a query right after the kept call (caught by ``run``)."""


def find_module(model: nn.Module, name: str) -> nn.Module:
    """The submodule ``name`` (dotted, as in ``model.named_modules()``) of ``model``.

    Raises:
        ValueError: if there is no such submodule; the message lists close names (or,
            without close ones, the model's last linear layers).

    Example:
        >>> net = nn.ModuleDict(
        ...     {"head": nn.ModuleDict({"in_proj": nn.Linear(2, 8)}), "out_proj": nn.Linear(8, 2)}
        ... )
        >>> find_module(net, "out_proj")
        Linear(in_features=8, out_features=2, bias=True)
        >>> find_module(net, "head.out_proj")
        Traceback (most recent call last):
        ...
        ValueError: ModuleDict has no submodule 'head.out_proj'; close names: head.in_proj, out_proj
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a module name must be a non-empty string, got {name!r}")
    modules = dict(model.named_modules())
    if name in modules:
        return modules[name]
    names = [n for n in modules if n]
    close = difflib.get_close_matches(name, names, n=5, cutoff=0.5)
    tail = name.rsplit(".", 1)[-1]
    close += [n for n in names if n.rsplit(".", 1)[-1] == tail and n not in close][:5]
    if close:
        hint = f"close names: {', '.join(close)}"
    else:
        linear = [n for n, m in modules.items() if isinstance(m, nn.Linear)][-5:]
        hint = f"its last linear layers: {', '.join(linear) or '(none)'}"
    raise ValueError(f"{type(model).__name__} has no submodule {name!r}; {hint}")


class FeatureTap:
    """Captures the input of one call of a named submodule, for one armed query at a time.

    Args:
        model: the policy's network (any ``nn.Module``).
        module: dotted name of the submodule whose *input* is wanted, e.g.
            ``"model.action_out_proj"`` for a LeRobot ``PI0Policy``.
        call: which call since arming to keep: 0 (default) the first, ``k`` the k-th, a
            negative index counts from the last.
        tokens: if given, the captured input must have ``tokens`` token positions
            (``[B, tokens, width]``); a flat ``[B * tokens, width]`` input is reshaped to that.
        dtype: the dtype of the returned features (float32 by default; None keeps the
            module's). The kept tensor is detached and copied.

    Attributes:
        name: the module's name; module: the module; calls: how many times the hook fired
            since the tap was last armed.

    Raises:
        ValueError: if ``module`` does not name a submodule of ``model`` (close names
            listed).
    """

    def __init__(
        self,
        model: nn.Module,
        module: str,
        call: int = 0,
        tokens: int | None = None,
        dtype: torch.dtype | None = torch.float32,
    ) -> None:
        if isinstance(call, bool) or not isinstance(call, int):
            raise ValueError(f"call must be an int (0: the first call), got {call!r}")
        if tokens is not None and (isinstance(tokens, bool) or tokens < 1):
            raise ValueError(f"tokens must be a positive int or None, got {tokens!r}")
        self.name = module
        self.module = find_module(model, module)
        self.call = call
        self.tokens = tokens
        self.dtype = dtype
        self.calls = 0
        self._kept: deque[torch.Tensor] = deque(maxlen=max(1, -call))
        self._handle: Any = None
        self._stop = False

    # ----------------------------------------------------------------------- arming
    @property
    def armed(self) -> bool:
        """Whether the hook is registered."""
        return self._handle is not None

    def arm(self) -> FeatureTap:
        """Registers the hook (if not yet) and forgets every earlier call."""
        self.calls = 0
        self._kept.clear()
        if self._handle is None:
            self._handle = self.module.register_forward_pre_hook(self._hook, with_kwargs=True)
        return self

    def remove(self) -> None:
        """Removes the hook (idempotent); the kept features stay readable."""
        if self._handle is not None:
            self._handle.remove()
            self._handle = None
        self._stop = False

    def __enter__(self) -> FeatureTap:
        return self.arm()

    def __exit__(self, *exc: object) -> None:
        self.remove()

    # ------------------------------------------------------------------------ capture
    def _hook(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        index = self.calls
        self.calls += 1
        if self.call >= 0 and index != self.call:
            return
        x = args[0] if args else next(iter(kwargs.values()), None)
        if not isinstance(x, torch.Tensor):
            raise FeatureTapError(
                f"the input of {self.name!r} ({type(module).__name__}) is not a tensor: "
                f"{type(x).__name__}"
            )
        x = x.detach()
        self._kept.append(x.clone() if self.dtype is None else x.to(self.dtype, copy=True))
        if self._stop:
            raise _StopQuery

    def _shaped(self, x: torch.Tensor) -> torch.Tensor:
        h = self.tokens
        if x.ndim == 2 and h is not None and x.shape[0] % h == 0:
            x = x.reshape(x.shape[0] // h, h, x.shape[1])
        if x.ndim != 3:
            raise FeatureTapError(
                f"the input of {self.name!r} has shape {tuple(x.shape)}; token features "
                "[B, H, width] were expected" + ("" if h else " (pass tokens=H to reshape)")
            )
        if h is not None and x.shape[1] != h:
            raise FeatureTapError(
                f"the input of {self.name!r} has {x.shape[1]} token positions "
                f"({tuple(x.shape)}), not tokens={h}"
            )
        return x

    @property
    def features(self) -> torch.Tensor:
        """The kept input ``[B, H, width]`` of the last armed query.

        Raises:
            FeatureTapError: if the hook never fired, or fired fewer times than ``call``
                needs, since the tap was armed.
        """
        need = self.call + 1 if self.call >= 0 else -self.call
        if self.calls == 0:
            raise FeatureTapError(
                f"the feature tap on {self.name!r} ({type(self.module).__name__}) never fired "
                "since it was armed: the query did not run this module (is it the module the "
                "sampler's forward uses? torch.compile'd and scripted code bypass Python hooks)"
            )
        if self.calls < need or not self._kept:
            raise FeatureTapError(
                f"the feature tap on {self.name!r} keeps call {self.call} but the module was "
                f"called {self.calls} time(s) since the tap was armed"
            )
        return self._shaped(self._kept[0])

    def run(
        self, fn: Callable[..., Any], *args: Any, stop: bool = False, **kwargs: Any
    ) -> tuple[Any, torch.Tensor]:
        """Arms the tap, runs ``fn(*args, **kwargs)`` (one query), removes the hook.

        Args:
            fn: the query, e.g. ``policy.predict_action_chunk``.
            stop: end the query right after the kept call (the hook raises an exception that
                ``run`` catches): for features only, one expert call instead of ``K``. The
                query's result is then None. Only with ``call >= 0``; the query must not
                swallow exceptions, and must not hold state a half-run query corrupts.

        Returns:
            ``(result, features)``.

        Example:
            >>> net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
            >>> tap = FeatureTap(net, "2")
            >>> def sampler(x):
            ...     for _ in range(10):
            ...         x = x + 0.1 * torch.cat([net(x), x[..., 2:]], -1)
            ...     return x
            >>> _, f = tap.run(sampler, torch.randn(4, 5, 3), stop=True)
            >>> f.shape, tap.calls
            (torch.Size([4, 5, 8]), 1)
        """
        if stop and self.call < 0:
            raise ValueError("stop=True needs call >= 0 (the last call is known only at the end)")
        self.arm()
        self._stop = stop
        result = None
        try:
            result = fn(*args, **kwargs)
        except _StopQuery:
            pass
        finally:
            self.remove()
        return result, self.features
