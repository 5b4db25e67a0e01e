"""Named settings of the learning pipeline: ``small`` (tests, demo) and ``paper``
(docs/design.md §3).

A preset is a frozen dataclass of frozen dataclasses; ``get_preset(name)``
rejects unknown names, and ``Preset.replace`` gives a validated variant::

    preset = get_preset("small").replace(data={"n_random": 20})
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from solvers.exceptions import ProblemError

__all__ = ["DataSettings", "TrainSettings", "EvalSettings", "Preset", "PRESETS", "get_preset"]


def _positive(name: str, value: float, integer: bool = False) -> None:
    if integer and (not isinstance(value, int) or isinstance(value, bool)):
        raise ProblemError(f"{name} must be an int, got {value!r}")
    if not math.isfinite(float(value)) or value <= 0:
        raise ProblemError(f"{name} must be finite and positive, got {value!r}")


def _fraction(name: str, value: float) -> None:
    if not (0.0 <= float(value) <= 1.0):
        raise ProblemError(f"{name} must lie in [0, 1], got {value!r}")


@dataclass(frozen=True)
class DataSettings:
    """Sizes and sampling of the three data sets (docs/design.md §3)."""

    dt: float = 0.1
    """Control and sampling period Δt (s)."""
    n_random: int = 1000
    """D_F: number of random-input trajectories."""
    random_horizon: float = 10.0
    """D_F: length T of each random-input trajectory (s)."""
    random_input_bound: float = 1.0
    """D_F: inputs are uniform in [−bound, bound]^m, held over each Δt."""
    random_feedback: bool | None = None
    """D_F: add the noise to the system's go-to-goal law aimed at random waypoints
    (None: the system's ``random_feedback``, True on the quadrotors)."""
    waypoint_period: float = 3.0
    """D_F with feedback: a trajectory's waypoint is redrawn every this many seconds."""
    n_expert: int = 1000
    """D_c: number of expert (NMPC) trajectories."""
    expert_horizon: float = 10.0
    """D_c: longest expert trajectory (s)."""
    expert_stop_at_goal: bool = True
    """D_c: end an expert trajectory ``expert_extra_steps`` after the goal is reached."""
    expert_extra_steps: int = 5
    """D_c: steps recorded after the goal is reached (teach the policy to stop)."""
    expert: str = "nmpc"
    """D_c: ``"nmpc"`` (safefilter.navigation.nmpc, constraints="expert") or ``"nominal"`` (the
    system's hand-written go-to-goal law; vehicle only — fast, for tests)."""
    expert_input_set: bool = False
    """D_c: the expert keeps ‖u‖ ≤ r_U (NMPC ``constraints="input"``; obstacles still
    ignored). False is the paper's expert, which ignores U: saturated into U it reaches
    the goal from 94/100 vehicle starts in free space with the steering kept first,
    44/100 radially (``learning.expert_ceiling``, ``policy_saturation_priority``)."""
    nmpc_horizon: int = 20
    """D_c: NMPC prediction horizon (steps)."""
    nmpc_solver: str = "ipopt"
    """D_c: NMPC NLP solver."""
    n_labelled: int = 10_000
    """D_h: labelled (x, u) training samples."""
    n_labelled_test: int = 10_000
    """D_h_test: held-out labelled samples (a separate seed stream)."""
    state_pad: float = 0.1
    """D_h: the state box X is padded by this much on every side (state units)."""
    input_pad: float = 0.2
    """D_h: the input box around U is padded by this much (input units)."""
    near_obstacle_fraction: float = 0.35
    """D_h: fraction of samples with the position near an obstacle surface."""
    near_input_fraction: float = 0.35
    """D_h: fraction of samples with the input near the boundary of U."""
    near_width: float = 0.05
    """D_h: standard deviation of the offset from a boundary (position / input units)."""
    state_margin: float = 0.0
    """D_h: a position is labelled safe only with clearance > state_margin (m)."""
    input_margin: float = 0.02
    """D_h: an input is labelled safe only with ‖u‖ ≤ r_U − input_margin; a small
    margin keeps the learned zero level set inside U (0 input violations)."""
    test_uniform: bool = True
    """D_h_test: uniform over the padded box (no near-boundary oversampling), so its sign
    accuracy measures the whole box; the near-boundary accuracy is reported apart."""
    shard_size: int = 100
    """Trajectories (D_F, D_c) or 10·shard_size samples (D_h) per shard."""

    def __post_init__(self) -> None:
        for name in (
            "dt",
            "random_horizon",
            "random_input_bound",
            "expert_horizon",
            "near_width",
            "waypoint_period",
        ):
            _positive(name, getattr(self, name))
        for name in (
            "n_random",
            "n_expert",
            "n_labelled",
            "n_labelled_test",
            "shard_size",
            "nmpc_horizon",
        ):
            _positive(name, getattr(self, name), integer=True)
        _fraction("near_obstacle_fraction", self.near_obstacle_fraction)
        _fraction("near_input_fraction", self.near_input_fraction)
        if self.near_obstacle_fraction + self.near_input_fraction > 1.0:
            raise ProblemError("near_obstacle_fraction + near_input_fraction must be <= 1")
        if self.expert not in ("nmpc", "nominal"):
            raise ProblemError(f"expert must be 'nmpc' or 'nominal', got {self.expert!r}")
        if self.state_pad < 0 or self.input_pad < 0 or self.state_margin < 0:
            raise ProblemError("state_pad, input_pad and state_margin must be >= 0")
        if self.input_margin < 0 or self.expert_extra_steps < 0:
            raise ProblemError("input_margin and expert_extra_steps must be >= 0")


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings of the three networks (Adam, early stopping)."""

    validation_fraction: float = 0.1
    """Share of each data set held out for early stopping (trajectory-wise for D_F)."""
    dynamics_epochs: int = 200
    dynamics_batch: int = 1024
    dynamics_lr: float = 2e-3
    rollout_steps: int = 0
    """Multi-step rollout loss over windows of this many steps (0: one-step loss only)."""
    rollout_weight: float = 1.0
    """Weight of the rollout loss relative to the one-step loss."""
    rollout_batch: int = 256
    """Windows per rollout-loss batch."""
    policy_epochs: int = 300
    policy_batch: int = 512
    policy_lr: float = 2e-3
    policy_saturation: float | None = 0.9
    """π_θ's output is smoothly saturated to this fraction of r_U (None: not at all).
    [choice] The expert ignores U (up to ‖u‖ ≈ 2.5 on the vehicle); tracking it with
    K·Δt = 1 makes u̇ so large that the zero-order-hold step overshoots the input set
    even with the analytic oracle (measured: 498 violation steps in 20 starts)."""
    policy_saturation_knee: float = 0.0
    """Radial saturation only (systems without ``saturation_priority``, or
    ``policy_saturation_priority=False``): π_θ's output is left untouched up to this
    fraction of the saturation radius
    (``learning.networks.soft_knee_saturation``; 0: r·tanh(‖u‖/r), which also shrinks
    inputs well inside U). Measured on the vehicle (``paper-input`` expert, free space,
    100 starts): the expert saturated with knee 0 reaches the goal from 78/100 starts,
    with knee 0.8 from 89/100 (the expert itself 93/100); the retrained pipeline with
    0.8 lifted the learned filter from 42 to 50/100 there, but on the ``paper`` preset
    its retrained h_θ scored 99.18% and let the car 2.6 mm into an obstacle, so the
    default stays 0 (README, "Where our measurements disagree")."""
    policy_saturation_priority: bool = True
    """Saturate the system's ``saturation_priority`` inputs first (the vehicle's steering;
    ``learning.networks.priority_saturation``, tanh form, knee ignored) where the system
    declares them; radial otherwise. [choice] Measured on the vehicle (``paper``
    expert, free space, 100 evaluation starts, ``python -m learning.expert_ceiling``):
    the expert saturated radially reaches the goal from 44/100 starts, with the steering
    kept first (fraction 0.8) from 94/100; the same π_θ network 30 → 79/100."""
    policy_priority_fraction: float = 0.8
    """The priority inputs are saturated within this fraction of π_θ's radius."""
    policy_rotation_copies: int = 0
    """D_c for π_θ: add this many copies of every expert trajectory, each rotated about
    the goal by its own random angle (``learning.augment``). Only for systems with that
    symmetry (``rotate_about_goal``: the vehicle, whose dynamics and expert goal cost
    are invariant under rotations about the goal); others train on D_c as it is, and
    the training summary says so. [choice] The expert starts cover one quadrant around
    the goal; a subgoal of the deadlock supervisor (``GoalSwitchingPolicy`` shifts the
    state) and every overshoot put π_θ outside it."""
    barrier_epochs: int = 400
    barrier_batch: int = 512
    barrier_lr: float = 2e-3
    barrier_patience: int | None = None
    """Early-stopping patience of h_θ alone (None: ``patience``)."""
    barrier_select: str = "loss"
    """Which epoch's h_θ is kept: the lowest validation ``"loss"``, or the highest
    validation sign ``"accuracy"`` (ties by the loss)."""
    barrier_activation: str = "relu"
    """``"relu"`` (the paper) or ``"softplus"`` (smooth ∂h/∂u); see docs/design.md §3."""
    barrier_eps: float = 0.01
    """ε, the margin of the ICBF term."""
    barrier_v_max: float = 1.0
    """v_max, the bound on the correction ‖v‖ in the ICBF term."""
    barrier_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Weights of the (safe, unsafe, ICBF) terms."""
    barrier_shaping: float = 0.0
    """[choice] Weight of the structured-target term (``learning.shaping``); 0 is the
    paper's loss alone. Measured on the vehicle ``small`` run: without it h_θ is a
    plateau with a thin wall at the obstacle and the learned filter collides."""
    barrier_alpha: float = 5.0
    """α of the structured target's obstacle rows (1/s)."""
    barrier_beta: float = 15.0
    """β of the structured target's soft minimum over its rows."""
    barrier_shaping_clip: float | None = None
    """The structured target is clipped to ±this (None: not clipped): h_θ only needs
    the target's shape near the boundary, not its growth far from the obstacles."""
    barrier_inflate: float = 0.03
    """Obstacle inflation of the structured target (m): a margin for the fit error of h_θ."""
    patience: int = 30
    """Early stopping: epochs without a better validation loss."""
    lr_decay: float = 0.1
    """The learning rate decays (cosine) to lr · lr_decay over the epochs."""

    def __post_init__(self) -> None:
        for name in (
            "dynamics_epochs",
            "dynamics_batch",
            "policy_epochs",
            "policy_batch",
            "barrier_epochs",
            "barrier_batch",
            "patience",
            "rollout_batch",
        ):
            _positive(name, getattr(self, name), integer=True)
        if self.barrier_patience is not None:
            _positive("barrier_patience", self.barrier_patience, integer=True)
        for name in ("dynamics_lr", "policy_lr", "barrier_lr", "barrier_v_max"):
            _positive(name, getattr(self, name))
        _fraction("validation_fraction", self.validation_fraction)
        _fraction("lr_decay", self.lr_decay)
        if self.policy_saturation is not None:
            _positive("policy_saturation", self.policy_saturation)
        if not (0.0 <= self.policy_saturation_knee < 1.0):
            raise ProblemError(
                f"policy_saturation_knee must lie in [0, 1), got {self.policy_saturation_knee}"
            )
        if not (0.0 < self.policy_priority_fraction < 1.0):
            raise ProblemError(
                f"policy_priority_fraction must lie in (0, 1), got {self.policy_priority_fraction}"
            )
        if not isinstance(self.policy_rotation_copies, int) or self.policy_rotation_copies < 0:
            raise ProblemError(
                f"policy_rotation_copies must be an int >= 0, got {self.policy_rotation_copies!r}"
            )
        if self.rollout_steps < 0 or self.rollout_weight < 0 or self.barrier_eps < 0:
            raise ProblemError("rollout_steps, rollout_weight and barrier_eps must be >= 0")
        if self.barrier_select not in ("loss", "accuracy"):
            raise ProblemError(
                f"barrier_select must be 'loss' or 'accuracy', got {self.barrier_select!r}"
            )
        if self.barrier_activation not in ("relu", "softplus", "tanh"):
            raise ProblemError(
                f"barrier_activation must be 'relu', 'softplus' or 'tanh', "
                f"got {self.barrier_activation!r}"
            )
        if len(self.barrier_weights) != 3 or min(self.barrier_weights) < 0:
            raise ProblemError("barrier_weights must be three non-negative floats")


@dataclass(frozen=True)
class EvalSettings:
    """Closed-loop evaluation (docs/design.md §5) and the filter's constants."""

    n_starts: int = 100
    """Seeded initial states, drawn from a stream disjoint from the training draws."""
    horizon: float = 10.0
    """Closed-loop length (s)."""
    goal_tolerance: float = 0.05
    """Success: position within this distance of the goal (ε₁)."""
    gamma: float = 1.0
    """γ₀ of the learned filter's linear class-K γ(h) = γ₀ h (1/s); also used in training."""
    gain: float = 10.0
    """K of the tracking law φ = ∂π/∂x·F − K(u − π) (1/s)."""
    oracle_alpha: float = 5.0
    """α of the analytic oracle's obstacle rows."""
    oracle_gamma: float = 5.0
    """γ₀ of the analytic oracle (docs/design.md §4: γ₀ ≥ α)."""
    n_rollouts: int = 100
    """Held-out random-input trajectories for F_θ's 10 s rollout error."""
    modes: tuple[str, ...] = ("closed_form", "qp")
    """Filter modes evaluated for the learned controller."""

    def __post_init__(self) -> None:
        for name in ("n_starts", "n_rollouts"):
            _positive(name, getattr(self, name), integer=True)
        for name in ("horizon", "goal_tolerance", "gamma", "gain", "oracle_alpha", "oracle_gamma"):
            _positive(name, getattr(self, name))
        bad = [m for m in self.modes if m not in ("closed_form", "qp")]
        if bad or not self.modes:
            raise ProblemError(f"modes must be a non-empty subset of closed_form, qp; got {bad}")


@dataclass(frozen=True)
class Preset:
    """A named, complete setting of data generation, training and evaluation."""

    name: str
    data: DataSettings = field(default_factory=DataSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    evaluation: EvalSettings = field(default_factory=EvalSettings)

    def replace(self, **groups: Any) -> Preset:
        """A copy with some fields changed: ``replace(data={"n_random": 20})``.

        Unknown groups or field names raise ProblemError.
        """
        changes: dict[str, Any] = {}
        for group, values in groups.items():
            if group not in ("data", "train", "evaluation", "name"):
                raise ProblemError(
                    f"unknown preset group {group!r}; expected data, train, evaluation or name"
                )
            if group == "name":
                changes["name"] = str(values)
                continue
            current = getattr(self, group)
            known = {f.name for f in dataclasses.fields(current)}
            unknown = set(values) - known
            if unknown:
                raise ProblemError(
                    f"unknown {group} settings {sorted(unknown)}; known: {sorted(known)}"
                )
            changes[group] = dataclasses.replace(current, **values)
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Preset:
        """Inverse of ``as_dict``; unknown fields raise ProblemError."""
        try:
            train = dict(data["train"])
            train["barrier_weights"] = tuple(train.get("barrier_weights", (1.0, 1.0, 1.0)))
            evaluation = dict(data["evaluation"])
            evaluation["modes"] = tuple(evaluation.get("modes", ("closed_form", "qp")))
            return cls(
                name=str(data["name"]),
                data=DataSettings(**data["data"]),
                train=TrainSettings(**train),
                evaluation=EvalSettings(**evaluation),
            )
        except (KeyError, TypeError) as err:
            raise ProblemError(f"not a valid preset dict: {err}") from err


PRESETS: dict[str, Preset] = {
    # Seconds to a few minutes on 2 cores: the tests and `make demo`.
    "small": Preset(
        name="small",
        data=DataSettings(
            n_random=120,
            n_expert=60,
            n_labelled=20_000,
            n_labelled_test=3000,
            shard_size=30,
            state_margin=0.03,
        ),
        train=TrainSettings(
            dynamics_epochs=60,
            dynamics_batch=512,
            policy_epochs=150,
            policy_batch=256,
            barrier_epochs=150,
            barrier_batch=256,
            patience=25,
            # [choice] 20,000 labels, all 150 epochs, the most accurate epoch kept.
            # Measured (vehicle, 20 starts): 6,000 labels and early stopping gave h_θ
            # 97.37% and 278 collision steps for the learned filter; this 99.00% and 0
            # (with the supervisor too).
            barrier_patience=150,
            barrier_select="accuracy",
            policy_rotation_copies=3,
        ),
        evaluation=EvalSettings(n_starts=20, n_rollouts=20),
    ),
    # docs/design.md §3's sizes, except D_h: [choice] 100,000 labelled samples instead of
    # 10,000. Measured on the vehicle (paper loss, same F_θ and π_θ): 10,000 samples
    # give h_θ 97.5% held-out sign accuracy (98.2% after 1,500 epochs: it overfits
    # from epoch ~170), 100,000 give 99.5%.
    #
    # [choice] Both presets label a position safe only with 3 cm of clearance
    # (state_margin). A hinge-trained h_θ places its zero level set within ~1–2 cm of
    # the labels' boundary, on either side; with the margin it stays outside the true
    # obstacles, and the filter's look-ahead guard keeps the state on its safe side.
    # Measured on the vehicle (paper preset, same F_θ and π_θ): without the margin
    # 24/100 trajectories enter an obstacle (with the look-ahead guard too, ≤ 2 cm
    # deep); with it 0/100, min clearance 1.1 cm.
    "paper": Preset(
        name="paper",
        data=DataSettings(n_labelled=100_000, state_margin=0.03),
        train=TrainSettings(
            dynamics_epochs=60,
            dynamics_batch=1024,
            rollout_steps=0,
            policy_epochs=200,
            barrier_epochs=300,
            patience=60,
            # [choice] h_θ trains all its epochs and keeps the epoch with the best
            # validation sign accuracy: with the rotation-augmented π_θ the lowest
            # validation loss comes at epoch ~145 (patience 60 stops at ~206) with
            # 99.45% held-out accuracy, and that h_θ let the learned vehicle touch an
            # obstacle once.
            barrier_patience=300,
            barrier_select="accuracy",
            policy_rotation_copies=3,
        ),
        evaluation=EvalSettings(),
    ),
}
# [choice] The paper preset with an expert that keeps the input set (obstacles still
# ignored). Measured on the vehicle with π_θ's radial saturation: π_θ reached the goal
# in free space from 73/100 starts instead of 30/100; with the steering-first
# saturation (the default) the two presets are level: 80/100 and 79/100
# (``python -m learning.expert_ceiling RUN``).
PRESETS["paper-input"] = PRESETS["paper"].replace(
    name="paper-input", data={"expert_input_set": True}
)


def get_preset(name: str | Preset) -> Preset:
    """The preset called ``name`` (``"small"`` or ``"paper"``); a Preset passes through."""
    if isinstance(name, Preset):
        return name
    if name not in PRESETS:
        raise ProblemError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
