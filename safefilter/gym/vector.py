"""``SafeVectorActionWrapper``: one ICBF safety filter for every sub-env of a vector env.

Each ``step(actions)`` filters the N agents' actions in one call,
``safefilter.batch.filter_batch(filt, X, actions, U_held)``: sub-env i's action is
the nominal input of its own filter step from the input that sub-env holds, at its
state ``X[i]``. The wrapper holds the N inputs (the ICBF's extra state, one per
sub-env) and starts a sub-env's input afresh when its episode ends, following the
vector env's autoreset mode (gymnasium ≥ 1.0, ``env.metadata["autoreset_mode"]``):

- ``NEXT_STEP`` (gymnasium's default): a sub-env whose episode ended at step t is
  reset by step t + 1, which ignores its action; that row is not filtered at t + 1
  (the wrapper passes the agent's action, clipped into the box) and its filter starts
  from the new episode at t + 2;
- ``SAME_STEP``: the sub-env is reset inside step t; its filter starts afresh at
  t + 1;
- ``DISABLED``: the user resets sub-envs with ``reset(options={"reset_mask": mask})``;
  the masked rows start afresh.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorActionWrapper, VectorEnv

from solvers.exceptions import ProblemError

from ..batch import BatchResult, filter_batch
from .wrapper import box_centre, checked_box, clip_to_box

__all__ = ["SafeVectorActionWrapper", "vector_env_states"]


def vector_env_states(env: VectorEnv) -> np.ndarray:
    """The default ``state_fn``: every sub-env's ``unwrapped.state``
    (``env.get_attr("state")``), stacked to (N, n).

    Raises
    ------
    ProblemError
        When a sub-env has no ``state`` (or it is None) or the states are not finite
        1-D arrays of one length.
    """
    get_attr = getattr(env, "get_attr", None)  # SyncVectorEnv and AsyncVectorEnv have it
    if get_attr is None:
        raise ProblemError(
            f"{type(env).__name__} has no get_attr; pass state_fn(env) -> X (N, n) to "
            "SafeVectorActionWrapper"
        )
    try:
        states = get_attr("state")
    except AttributeError as err:
        raise ProblemError(
            "state_fn=None reads every sub-env's 'state' attribute, but the vector env "
            f"has none ({err}); pass state_fn(env) -> X (N, n) to SafeVectorActionWrapper"
        ) from err
    if any(s is None for s in states):
        raise ProblemError(
            "a sub-env's 'state' is None (call env.reset() first), or pass "
            "state_fn(env) -> X (N, n) to SafeVectorActionWrapper"
        )
    try:
        X = np.stack([np.asarray(s, dtype=float) for s in states])
    except ValueError as err:
        raise ProblemError(f"the sub-envs' states must be 1-D arrays of one length: {err}") from err
    return X


class SafeVectorActionWrapper(VectorActionWrapper):
    """Filter every sub-env's action of a vector env through an ICBF safety filter.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        Its ``single_action_space`` must be a ``gymnasium.spaces.Box`` (m elements,
        any shape: the filter sees the flattened action).
    filt : safefilter.ICBFFilter
        Built for one sub-env's model (x (n,), u (m,)), as for ``SafeActionWrapper``;
        give it an input-set guard for the action box. Its held input is not used: the
        wrapper holds one per sub-env.
    state_fn : callable env -> X (N, n), or None
        The sub-envs' states. None: ``vector_env_states`` (every sub-env's
        ``unwrapped.state``, which the ``safefilter/...`` envs have).

    Notes
    -----
    The actions passed to the inner env always lie in the action box and are finite
    (clipped as ``SafeActionWrapper`` clips, ``info["safefilter_clipped"]`` per row).
    The step's info gains ``info["safefilter_status"]`` (N,) (``FilterResult.status``
    values; "reset" for a row the env is resetting), ``info["safefilter_guarded"]``
    (N,), ``info["safefilter_action"]`` (N, ...) and ``info["safefilter_clipped"]``
    (N,); ``last_result`` is the step's ``BatchResult``.

    Raises
    ------
    ProblemError
        When the action space is not a Box, the actions do not have N × m elements,
        or ``state_fn`` gives no finite (N, n) array.
    """

    def __init__(
        self,
        env: VectorEnv,
        filt: Any,
        state_fn: Callable[[VectorEnv], Any] | None = None,
    ) -> None:
        space, self._low, self._high = checked_box(
            "SafeVectorActionWrapper",
            "env.single_action_space",
            getattr(env, "single_action_space", None),
            filt,
        )
        super().__init__(env)
        self.filt = filt
        self.state_fn = vector_env_states if state_fn is None else state_fn
        self._space: spaces.Box = space
        self._N = int(env.num_envs)
        m = self._low.size
        self._held = np.full((self._N, m), np.nan)
        self._resetting = np.zeros(self._N, dtype=bool)
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        self._autoreset = AutoresetMode(mode) if isinstance(mode, str) else mode
        self._last_result: BatchResult | None = None
        self._last_extra: dict[str, np.ndarray] = {}

    @property
    def held_inputs(self) -> np.ndarray:
        """(N, m) the input each sub-env holds (NaN rows: a new episode)."""
        return self._held.copy()

    @property
    def last_result(self) -> BatchResult | None:
        """The ``BatchResult`` of the latest step that filtered a row (None before the
        first); its rows are the sub-envs not being reset at that step."""
        return self._last_result

    def reset(
        self, *, seed: Any = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start afresh the held inputs of the sub-envs being reset (all of them, or
        ``options["reset_mask"]``), then reset the inner env."""
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            self.filt.reset()
            self._held[:] = np.nan
            self._resetting[:] = False
        else:
            mask = np.asarray(mask, dtype=bool).reshape(-1)
            if mask.shape != (self._N,):
                raise ProblemError(
                    f"options['reset_mask'] must have shape ({self._N},), got {mask.shape}"
                )
            self._held[mask] = np.nan
            self._resetting[mask] = False
        return self.env.reset(seed=seed, options=options)

    def actions(self, actions: Any) -> np.ndarray:
        """The safe inputs for the agents' ``actions`` (N, ...) at the sub-envs' current
        states, shaped and typed as the vector env's action space."""
        N, m = self._N, self._low.size
        nominal = np.asarray(actions, dtype=float)
        if nominal.size != N * m:
            raise ProblemError(
                f"actions must have {N} × {m} elements (num_envs × the single action "
                f"space's {self._space.shape}), got shape {np.shape(actions)}"
            )
        nominal = nominal.reshape(N, m)
        rows = np.flatnonzero(~self._resetting)
        u = np.where(np.isfinite(nominal), nominal, box_centre(self._low, self._high))
        status = np.full(N, "reset", dtype=object)
        guarded = np.zeros(N, dtype=bool)
        if rows.size:
            X = np.asarray(self.state_fn(self.env), dtype=float)
            if X.ndim != 2 or X.shape[0] != N or not np.all(np.isfinite(X)):
                raise ProblemError(
                    f"state_fn(env) must return a finite (N, n) array with N = {N}, "
                    f"got shape {X.shape}"
                )
            result = filter_batch(self.filt, X[rows], nominal[rows], self._held[rows])
            u[rows] = result.u_next
            status[rows] = result.status
            guarded[rows] = result.guarded
            self._held[rows] = result.u_next
            self._last_result = result
        u, clipped = clip_to_box(u, self._low, self._high)
        safe = u.reshape((N,) + tuple(self._space.shape)).astype(self._space.dtype)
        safe = np.clip(safe, self._space.low, self._space.high)
        self._last_extra = {
            "safefilter_status": status.astype(str),
            "safefilter_guarded": guarded,
            "safefilter_action": safe,
            "safefilter_clipped": clipped,
        }
        return safe

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Filter ``actions``, step the inner env with the safe inputs, add the
        ``safefilter_*`` entries to the info, and start afresh the held inputs of the
        sub-envs whose episodes ended (see the module doc)."""
        safe = self.actions(actions)
        reset_now = self._resetting.copy()
        obs, reward, terminated, truncated, info = self.env.step(safe)
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        if self._autoreset == AutoresetMode.NEXT_STEP:
            self._resetting = done & ~reset_now
            self._held[done | reset_now] = np.nan
        else:
            self._held[done] = np.nan
        info = dict(info)
        info.update(self._last_extra)
        return obs, reward, terminated, truncated, info
