"""``SafeActionWrapper``: an ICBF safety filter between an agent and any Box-action env."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from solvers.exceptions import ProblemError

__all__ = [
    "CLIP_TOLERANCE",
    "SafeActionWrapper",
    "box_centre",
    "checked_box",
    "clip_to_box",
    "env_state",
]

CLIP_TOLERANCE = 1e-9
"""A filter input outside the box by at most this much (relative, 1 + |u|) is
rounding: it is clipped without being reported as clipped."""


def checked_box(
    wrapper: str, name: str, space: Any, filt: Any
) -> tuple[spaces.Box, np.ndarray, np.ndarray]:
    """``space`` with its flattened ``low`` and ``high`` (m,), after checking that it is a
    Box and that ``filt`` has ``filter`` and ``reset``; ``ProblemError`` naming ``name``
    (the space's attribute) or ``filt`` otherwise."""
    if not isinstance(space, spaces.Box):
        raise ProblemError(
            f"{wrapper} needs {name} to be a gymnasium.spaces.Box (a continuous input), "
            f"got {name} = {space!r}"
        )
    if not hasattr(filt, "filter") or not hasattr(filt, "reset"):
        raise ProblemError(
            f"filt must be a safefilter.ICBFFilter (with filter() and reset()), got {filt!r}"
        )
    low = np.asarray(space.low, dtype=float).reshape(-1)
    return space, low, np.asarray(space.high, dtype=float).reshape(-1)


def box_centre(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The box's centre (m,), 0 on an infinite side, moved into [low, high]: the input
    that stands in for a non-finite one."""
    finite = np.isfinite(low) & np.isfinite(high)
    return np.clip(np.where(finite, 0.5 * (low + high), 0.0), low, high)


def clip_to_box(u: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, Any]:
    """``u`` (..., m) clipped into [low, high] (m,), and whether each row was moved by
    more than rounding (``CLIP_TOLERANCE``): a bool for u (m,), a (N,) array for (N, m)."""
    tol = CLIP_TOLERANCE * (1.0 + np.abs(u))
    moved = np.any((u < low - tol) | (u > high + tol), axis=-1)
    return np.clip(u, low, high), (bool(moved) if np.ndim(moved) == 0 else moved)


def env_state(env: gymnasium.Env) -> np.ndarray:
    """The default ``state_fn``: ``np.asarray(env.unwrapped.state, dtype=float)``, (n,).

    Raises
    ------
    ProblemError
        When the unwrapped env has no ``state`` attribute (or it is None), or it is
        not a finite 1-D array.
    """
    inner = env.unwrapped
    state = getattr(inner, "state", None)
    if state is None:
        raise ProblemError(
            f"state_fn=None reads env.unwrapped.state, but {type(inner).__name__} has no "
            "'state' attribute (or it is None: call env.reset() first); pass "
            "state_fn(env) -> x (n,) to SafeActionWrapper"
        )
    x = np.asarray(state, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ProblemError(
            f"the state of {type(inner).__name__} must be a finite 1-D array (n,), got {state!r}"
        )
    return x


class SafeActionWrapper(gymnasium.ActionWrapper):
    """Filter every action of an env through an ICBF safety filter.

    Each ``step(action)`` hands the agent's action to ``filt.filter(x, action)`` as
    the nominal input, with ``x = state_fn(env)`` the state before the step, and
    steps the inner env with the safe input. ``reset`` calls ``filt.reset()`` (a new
    episode: the filter forgets the input it held) before it resets the inner env.

    Parameters
    ----------
    env : gymnasium.Env
        Its ``action_space`` must be a ``gymnasium.spaces.Box`` (shape (m,), or any
        shape with m elements: the filter sees the flattened action).
    filt : safefilter.ICBFFilter
        Built for this env's model: ``F(x, u)`` with x (n,) as ``state_fn`` returns it
        and u (m,) the flattened action, and its barrier h(x, u). Give it an input-set
        guard for the action box (``guards=[sf.InputSetGuard(sf.Box(low, high))]``) so
        that the filter itself keeps the input in the action space.
    state_fn : callable env -> x (n,), or None
        The state the filter sees. None reads ``env.unwrapped.state`` (``env_state``),
        which the ``safefilter/...`` envs and gymnasium's classic-control envs have.

    Notes
    -----
    The input passed to the inner env always lies in ``env.action_space`` and is
    finite. Where the filter's input lies outside the action box (a filter without an
    input-set guard for this box, or rounding at its faces), the wrapper clips it into
    ``[low, high]``; it then casts to the space's dtype. A clip by more than rounding
    means the applied input is not the filter's: the ICBF guarantee is then for the
    filter's input, not the applied one; ``info["safefilter_clipped"]`` says so. A
    non-finite filter output (the filter is documented never to give one) is replaced
    by the last applied input, or the centre of the box.

    The step's info dict gains ``info["safefilter"]``, the step's ``FilterResult``,
    ``info["safefilter_action"]``, the input passed to the inner env, and
    ``info["safefilter_clipped"]`` (bool).

    Raises
    ------
    ProblemError
        When ``env.action_space`` is not a Box; on the first step, when ``state_fn``
        gives no finite 1-D state (see ``env_state``).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        filt: Any,
        state_fn: Callable[[gymnasium.Env], Any] | None = None,
    ) -> None:
        space, self._low, self._high = checked_box(
            "SafeActionWrapper", "env.action_space", env.action_space, filt
        )
        super().__init__(env)
        self.filt = filt
        self.state_fn = env_state if state_fn is None else state_fn
        self._space: spaces.Box = space
        self._centre = box_centre(self._low, self._high)
        self._last_applied: np.ndarray | None = None
        self._last_result: Any = None
        self._last_clipped = False

    @property
    def last_result(self) -> Any:
        """The ``FilterResult`` of the latest step (None before the first)."""
        return self._last_result

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """``filt.reset()``, then the inner env's reset."""
        self.filt.reset()
        self._last_applied = None
        self._last_result = None
        return self.env.reset(seed=seed, options=options)

    def action(self, action: Any) -> np.ndarray:
        """The safe input for the agent's ``action`` at the inner env's current state,
        shaped and typed as ``env.action_space``."""
        space = self._space
        nominal = np.asarray(action, dtype=float).reshape(-1)
        if nominal.shape != self._low.shape:
            raise ProblemError(
                f"action must have {self._low.size} elements (action space shape "
                f"{space.shape}), got shape {np.shape(action)}"
            )
        x = np.asarray(self.state_fn(self.env), dtype=float)
        if x.ndim != 1 or not np.all(np.isfinite(x)):
            raise ProblemError(f"state_fn(env) must return a finite 1-D array (n,), got {x!r}")
        u, result = self.filt.filter(x, nominal)
        u = np.asarray(u, dtype=float).reshape(-1)
        if not np.all(np.isfinite(u)):
            fallback = self._centre if self._last_applied is None else self._last_applied
            u = np.where(np.isfinite(u), u, fallback)
        u, clipped = clip_to_box(u, self._low, self._high)
        safe = u.reshape(space.shape).astype(space.dtype)
        # rounding to a narrower dtype stays within [low, high] (both are in the dtype)
        safe = np.clip(safe, space.low, space.high)
        self._last_applied = u
        self._last_result = result
        self._last_clipped = clipped
        return safe

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Filter ``action``, step the inner env with the safe input, and add
        ``info["safefilter"]`` (the ``FilterResult``), ``info["safefilter_action"]``
        and ``info["safefilter_clipped"]``."""
        safe = self.action(action)
        obs, reward, terminated, truncated, info = self.env.step(safe)
        info = dict(info)
        info["safefilter"] = self._last_result
        info["safefilter_action"] = safe
        info["safefilter_clipped"] = self._last_clipped
        return obs, reward, terminated, truncated, info
