"""The CasADi-defined learned step (learning.export) against the numpy ICBFFilter step:
symbolically, compiled from the generated C, and as an exported C folder built by make."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("casadi")

from helpers import randomize_normalization  # noqa: E402

import safefilter as sf  # noqa: E402
from learning.export import (  # noqa: E402
    STATUS,
    c_compiler,
    check_exportable,
    compile_filter,
    export_filter,
    step_function,
)
from learning.fast_inference import (  # noqa: E402
    NumpyBarrier,
    NumpyDynamics,
    NumpyPolicy,
    NumpyStructuredBarrier,
)
from learning.networks import BarrierNet, DynamicsNet, PolicyNet, capped_barrier  # noqa: E402
from learning.shaping import StructuredBarrier  # noqa: E402
from safefilter.class_k import CubicClassK  # noqa: E402
from safefilter.filter import ICBFFilter  # noqa: E402
from safefilter.guards import BarrierGuard, InputSetGuard, LookaheadGuard  # noqa: E402
from safefilter.integral_law import SimpleTrackingLaw, TrackingLaw  # noqa: E402
from safefilter.navigation.supervisor import GoalSwitchingPolicy  # noqa: E402
from safefilter.sets import Ball, Box  # noqa: E402
from solvers.atomic_io import atomic_write_json  # noqa: E402
from solvers.exceptions import ProblemError  # noqa: E402

N, M, ANGLES, HIDDEN = 3, 2, (2,), (32, 32)
needs_cc = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc/gcc)")


def _modules(
    activation: str = "relu",
    saturation: Any = 0.45,
    priority: tuple = (),
    h_shift: float = -0.07,
    steep: float = 20.0,
) -> tuple[Any, Any, Any]:
    """Seeded random F_θ, π_θ, h_θ (normalizations randomized); h_θ ``steep`` times
    steeper in u, so one Δt step of u can cross h = 0 and the guards bisect."""
    torch.manual_seed(0)
    dyn = randomize_normalization(
        DynamicsNet(N, M, hidden=HIDDEN, activation="tanh", angle_indices=ANGLES), 0
    )
    pol = randomize_normalization(
        PolicyNet(
            N, M, hidden=HIDDEN, angle_indices=ANGLES, saturation=saturation,
            saturation_priority=priority,
        ),
        1,
    )  # fmt: skip
    bar = randomize_normalization(
        BarrierNet(N, M, hidden=HIDDEN, activation=activation, angle_indices=ANGLES), 2
    )
    with torch.no_grad():
        list(bar.parameters())[-1].add_(h_shift)
        bar.mlp.net[0].weight[:, -M:] *= steep
    return dyn, pol, bar


def _filter(
    modules: tuple[Any, Any, Any] | None = None,
    law: str = "tracking",
    guards: str = "all",
    margin: float = 0.005,
    switching: bool = False,
    cap: float | None = None,
    **options: Any,
) -> ICBFFilter:
    dyn, pol, bar = _modules() if modules is None else modules
    if cap is not None:
        bar = capped_barrier(bar, cap)
    F, pi, h = NumpyDynamics(dyn), NumpyPolicy(pol), NumpyBarrier(bar)
    policy: Any = GoalSwitchingPolicy.for_system(pi, sf.Vehicle()) if switching else pi
    phi = TrackingLaw(policy, F, 10.0) if law == "tracking" else SimpleTrackingLaw(policy, 10.0)
    chosen: list[Any] = []
    if guards in ("all", "input"):
        chosen.append(InputSetGuard(Ball(np.zeros(M), 0.5)))
    if guards in ("all", "barrier"):
        chosen.append(BarrierGuard())
    if guards in ("all", "lookahead"):
        chosen.append(LookaheadGuard(margin=margin))
    if guards in ("barrier", "lookahead"):
        chosen.append(InputSetGuard(Ball(np.zeros(M), 0.5)))
    opts: dict[str, Any] = dict(dt=0.1, gamma=1.0, mode="closed_form", guards=chosen)
    opts.update(options)
    return ICBFFilter(F, h, phi, **opts)


def _samples(count: int, seed: int, u_range: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [rng.uniform(-1.5, 1.5, count), rng.uniform(-1.5, 1.5, count), rng.uniform(-4, 4, count)]
    )
    return x, rng.uniform(-u_range, u_range, (count, M))


def _compare(ref: ICBFFilter, fast: Any, x: np.ndarray, u: np.ndarray) -> dict[str, Any]:
    """Step both through the same states in order (warm starts carried by each); the
    largest |Δu_next|, how many guard decisions and statuses differ, and how often a
    guard acted."""
    worst, flips, statuses, guarded, warm = 0.0, 0, 0, 0, {"barrier": 0, "lookahead": 0}
    for xi, ui in zip(x, u):
        before = dict(ref._hints)
        a, ra = ref.step(xi, ui)
        for name in warm:
            warm[name] += ref._hints.get(name) != before.get(name)
        b, rb = fast.step(xi, ui)
        assert np.all(np.isfinite(b))
        worst = max(worst, float(np.max(np.abs(a - b))))
        flips += ra.guarded != rb.guarded
        statuses += ra.status != rb.status
        guarded += ra.guarded
        for name in ("v", "h", "p", "q", "phi"):
            np.testing.assert_allclose(getattr(rb, name), getattr(ra, name), rtol=1e-9, atol=1e-11)
    return {"worst": worst, "flips": flips, "statuses": statuses, "guarded": guarded, **warm}


CONFIGS = {
    "all guards": {},
    "barrier and input guards": dict(guards="barrier"),
    "no guards": dict(guards="none"),
    "paper update": dict(input_update="paper"),
    "simple law, cubic gamma": dict(law="simple", gamma=CubicClassK(2.0)),
    "margin 0.05, no warm start": dict(margin=0.05, warm_start=False),
    "goal switching": dict(switching=True),
    "capped barrier": dict(cap=0.02),
}


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_symbolic_step_matches_numpy_filter(config: str) -> None:
    """The casadi.Function itself (CasADi's virtual machine, no C), hints carried."""
    options = dict(CONFIGS[config])
    ref = _filter(**options)
    symbolic = step_function(ref)
    if options.get("switching"):
        ref.law.policy.set_goal(np.array([0.3, 0.8]))
    hints = np.array([-1.0, -1.0])
    x, u = _samples(200, 0)
    guarded = 0
    for xi, ui in zip(x, u):
        a, ra = ref.step(xi, ui)
        args = [xi, ui, hints]
        if symbolic.shift_size:
            args.append(np.asarray(ref.law.policy.shift))
        out = [np.asarray(o).ravel() for o in symbolic.function(*args)]
        np.testing.assert_allclose(out[0], a, rtol=0, atol=1e-12)
        assert bool(out[7][0]) == ra.guarded
        assert STATUS[int(out[6][0])] == ("solved" if ra.status == "solved" else "infeasible")
        if ref.warm_start:
            hints = out[8]
            expected = [ref._hints.get("barrier", -1.0), ref._hints.get("lookahead", -1.0)]
            np.testing.assert_array_equal(hints, expected)
        guarded += ra.guarded
    if config != "no guards":
        assert guarded >= 10  # the guards acted, not only the plain step


@pytest.mark.slow
@needs_cc
def test_compiled_step_matches_numpy_on_10000_states(tmp_path: Path) -> None:
    """The generated C, compiled and called as the step: next inputs within 1e-12 in
    float64 and the same guard decisions and statuses on 10,000 sampled states, where
    both guards' bisections ran hundreds of times (each a new warm-start fraction)."""
    ref = _filter(_modules(h_shift=0.05, steep=1.0), margin=0.05)
    fast = compile_filter(ref, tmp_path / "cache")
    x, u = _samples(10_000, 1, u_range=0.3)
    found = _compare(ref, fast, x, u)
    print(found)
    assert found["worst"] <= 1e-12
    assert found["flips"] == 0 and found["statuses"] == 0
    assert 1000 <= found["guarded"] < 10_000
    assert found["barrier"] >= 300 and found["lookahead"] >= 200
    np.testing.assert_array_equal(fast.hints, [ref._hints["barrier"], ref._hints["lookahead"]])


@needs_cc
@pytest.mark.parametrize(
    "activation, saturation, priority, law",
    [
        ("tanh", 0.45, (), "tracking"),
        ("softplus", 0.45, (), "simple"),
        ("relu", None, (), "tracking"),
        ("relu", 0.45, (0,), "tracking"),
    ],  # fmt: skip
)
def test_compiled_networks_and_saturations_match(
    tmp_path: Path, activation: str, saturation: Any, priority: tuple, law: str
) -> None:
    ref = _filter(_modules(activation, saturation, priority), law=law)
    fast = compile_filter(ref, tmp_path)
    x, u = _samples(300, 2)
    found = _compare(ref, fast, x, u)
    assert found["worst"] <= 1e-12 and found["flips"] == 0


COMPILED_CONFIGS = {
    "all guards": {},
    "barrier and input guards": dict(guards="barrier"),
    "look-ahead and input guards": dict(guards="lookahead"),
    "no guards": dict(guards="none"),
    "paper update": dict(input_update="paper"),
    "cubic gamma, margin 0": dict(gamma=CubicClassK(2.0), margin=0.0),
    "positive barrier, margin 0.035": dict(modules=dict(h_shift=0.0), margin=0.035),
}


@needs_cc
@pytest.mark.parametrize("config", sorted(COMPILED_CONFIGS))
def test_compiled_step_matches_numpy_on_every_guard_option(tmp_path: Path, config: str) -> None:
    """The compiled step on each guard, law and γ option: the numpy step's next inputs,
    guard decisions and statuses, warm starts carried by each. With h_θ(x, u_b) ≈
    0.03–0.05 and margin 0.035 the look-ahead's τ is the backup's own value or μ, so a
    wrong margin or τ would show."""
    options = dict(COMPILED_CONFIGS[config])
    modules = _modules(**options.pop("modules", {}))
    ref = _filter(modules, **options)
    fast = compile_filter(ref, tmp_path)
    x, u = _samples(150, 0)
    found = _compare(ref, fast, x, u)
    assert found["worst"] <= 1e-12
    assert found["flips"] == 0 and found["statuses"] == 0
    if config != "no guards":
        assert found["guarded"] >= 10  # the guards acted, not only the plain step
    with pytest.raises(ProblemError, match=r"shape \(3,\)"):
        fast.step(np.zeros(4), np.zeros(M))
    with pytest.raises(ProblemError, match=r"u \(2,\)"):
        fast.step(np.zeros(N), np.zeros(3))


@needs_cc
@pytest.mark.parametrize("guards", ["all", "barrier"])
def test_compiled_non_finite_state_falls_back_like_numpy(tmp_path: Path, guards: str) -> None:
    """A NaN or ±inf in any entry of x or u: the numpy filter's fallback, status, guard
    flag and next input (finite), and h where numpy's is NaN."""
    ref = _filter(guards=guards)
    fast = compile_filter(ref, tmp_path)
    for bad in (np.nan, np.inf, -np.inf):
        for k in range(N + M):
            x, u = np.array([0.3, 0.2, 0.1]), np.array([0.1, -0.1])
            if k < N:
                x[k] = bad
            else:
                u[k - N] = bad
            a, ra = ref.step(x, u)
            b, rb = fast.step(x, u)
            assert rb.status == ra.status and rb.fallback == ra.fallback
            assert rb.guarded == ra.guarded
            np.testing.assert_array_equal(b, a)
            np.testing.assert_array_equal(rb.h, ra.h)
            assert np.all(np.isfinite(b)) and np.all(np.isfinite(rb.v))


@needs_cc
def test_compiled_reset_forgets_the_warm_start(tmp_path: Path) -> None:
    """After ``reset()`` the warm-start fractions are gone, in the compiled filter and
    its reference: the next step is a fresh numpy filter's, fractions included."""
    modules = _modules(h_shift=0.05, steep=1.0)
    ref = _filter(modules, margin=0.05)
    fast = compile_filter(ref, tmp_path)
    np.testing.assert_array_equal(fast.hints, [-1.0, -1.0])
    for x, u in zip(*_samples(150, 0)):
        fast.step(x, u)
        if np.all(fast.hints != -1.0):
            break
    else:
        raise AssertionError("no state where both guards bisect")
    fast.step(x, u)
    fast.reset()
    np.testing.assert_array_equal(fast.hints, [-1.0, -1.0])
    assert not ref._hints
    fresh = _filter(modules, margin=0.05)
    a, ra = fresh.step(x, u)
    b, rb = fast.step(x, u)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
    assert rb.guarded == ra.guarded
    expected = [fresh._hints.get(name, -1.0) for name in ("barrier", "lookahead")]
    np.testing.assert_array_equal(fast.hints, expected)


@needs_cc
def test_compiled_non_finite_arguments_fall_back_like_numpy(tmp_path: Path) -> None:
    ref = _filter()
    fast = compile_filter(ref, tmp_path)
    symbolic = fast.symbolic.function
    for bad in (np.nan, np.inf):
        x, u = np.array([0.3, bad, 0.1]), np.array([0.1, -0.1])
        a, ra = ref.step(x, u)
        b, rb = fast.step(x, u)
        np.testing.assert_array_equal(b, a)
        assert rb.status == ra.status
        # the C's own fallback (status 3: x not finite, the input held; 4: u not finite)
        out = [np.asarray(o).ravel() for o in symbolic(x, u, [-1.0, -1.0])]
        np.testing.assert_array_equal(out[0], u)
        assert out[6][0] == 3.0
        out = [np.asarray(o).ravel() for o in symbolic(np.zeros(N), [bad, 0.0], [-1.0, -1.0])]
        np.testing.assert_array_equal(out[0], ref.backup_input)
        assert out[6][0] == 4.0


@needs_cc
def test_compiled_state_out_of_domain_falls_back_like_numpy(tmp_path: Path) -> None:
    """Finite entries each below DOMAIN_LIMIT (1e100) whose norm is above it: the numpy
    filter's test is the norm, and the compiled step must answer as it does."""
    ref = _filter()
    fast = compile_filter(ref, tmp_path)
    for x, u in (
        (np.array([8e99, 8e99, 0.1]), np.array([0.1, -0.1])),
        (np.array([0.3, -0.2, 0.1]), np.array([8e99, -8e99])),
    ):
        a, ra = ref.step(x, u)
        b, rb = fast.step(x, u)
        np.testing.assert_array_equal(b, a)
        assert (rb.status, rb.flags) == (ra.status, ra.flags)


@needs_cc
def test_generated_fmax_fmin_keep_ieee_semantics(tmp_path: Path) -> None:
    """The generated file's fmax and fmin, rewritten as comparisons (so they inline),
    against C99's fmax/fmin (numpy's np.fmax/np.fmin) on NaN and ±inf pairs."""
    import ctypes

    import casadi as ca

    from learning.export.codegen import contiguous_products

    a, b = ca.MX.sym("a", 8), ca.MX.sym("b", 8)
    fn = ca.Function("minmax", [a, b], [ca.fmax(a, b), ca.fmin(a, b)])
    gen = ca.CodeGenerator("minmax.c", {"casadi_real": "double"})
    gen.add(fn)
    gen.generate(str(tmp_path) + "/")
    source = contiguous_products((tmp_path / "minmax.c").read_text())
    assert "return fmax(" not in source and "static casadi_real casadi_fmax(" in source
    (tmp_path / "minmax.c").write_text(source)
    lib = tmp_path / "minmax.so"
    cc = [c_compiler(), "-O3", "-fPIC", "-shared"]
    subprocess.run([*cc, str(tmp_path / "minmax.c"), "-o", str(lib), "-lm"], check=True)
    so = ctypes.CDLL(str(lib))
    nan, inf = np.nan, np.inf
    xs = np.array([nan, 1.0, nan, -inf, inf, 2.0, -3.0, 0.5])
    ys = np.array([1.0, nan, nan, 5.0, -1.0, 2.0, -inf, -0.5])
    out_max, out_min = np.zeros(8), np.zeros(8)
    ptr = ctypes.POINTER(ctypes.c_double)
    args = (ptr * 2)(xs.ctypes.data_as(ptr), ys.ctypes.data_as(ptr))
    res = (ptr * 2)(out_max.ctypes.data_as(ptr), out_min.ctypes.data_as(ptr))
    iw, w = (ctypes.c_longlong * 8)(), (ctypes.c_double * 64)()
    assert so.minmax(args, res, iw, w, 0) == 0
    np.testing.assert_array_equal(out_max, np.fmax(xs, ys))
    np.testing.assert_array_equal(out_min, np.fmin(xs, ys))


def _rewritten(tmp_path: Path, stem: str, real: str, functions: list[Any]) -> str:
    """CasADi's generated C of ``functions`` as ``casadi_real`` ``real``, with its helpers
    rewritten as the compiled step's are (``contiguous_products``)."""
    import casadi as ca

    from learning.export.codegen import contiguous_products

    gen = ca.CodeGenerator(f"{stem}.c", {"casadi_real": real})
    for function in functions:
        gen.add(function)
    gen.generate(str(tmp_path) + "/")
    return contiguous_products((tmp_path / f"{stem}.c").read_text())


def _load(tmp_path: Path, stem: str, source: str) -> Any:
    """``source`` built as the compiled step is (``learning.export.compiled.CFLAGS``)."""
    import ctypes

    from learning.export.compiled import CFLAGS

    path, lib = tmp_path / f"{stem}.c", tmp_path / f"{stem}.so"
    path.write_text(source)
    subprocess.run([c_compiler(), *CFLAGS, str(path), "-o", str(lib), "-lm"], check=True)
    return ctypes.CDLL(str(lib))


@pytest.mark.skipif(c_compiler() is None, reason="no C compiler")
@pytest.mark.parametrize("real", ["double", "float"])
def test_rewritten_matrix_product_is_the_product(tmp_path: Path, real: str) -> None:
    """The rewritten ``casadi_mtimes_dense`` (blocks of 512 bytes of rows, a scalar loop
    for the rest) against the exact product, within the error bound of a float sum of
    c terms, c·ε·|W||A|, on row counts below, at and around the block (64 doubles,
    128 floats) and on several columns: a wrong index or a dropped row breaks it by O(1)."""
    import casadi as ca

    from learning.export.compiled import _Kernel

    sizes = [(1, 6, 1), (3, 128, 1), (63, 7, 1), (64, 128, 1), (65, 9, 2), (127, 128, 1),
             (128, 128, 1), (129, 33, 3), (300, 64, 2)]  # fmt: skip
    precision, dtype = ("float64", np.float64) if real == "double" else ("float32", np.float32)
    products = []
    for r, c, k in sizes:
        W, A = ca.MX.sym("W", r, c), ca.MX.sym("A", c, k)
        products.append(ca.Function(f"mt_{r}_{c}_{k}", [W, A], [ca.mtimes(W, A)]))
    source = _rewritten(tmp_path, f"mt_{real}", real, products)
    assert "CASADI_MTIMES_BLOCK" in source and "casadi_mtimes_dense(" in source
    lib = _load(tmp_path, f"mt_{real}", source)
    rng = np.random.default_rng(0)
    for r, c, k in sizes:
        W = rng.standard_normal((r, c)).astype(dtype)
        A = rng.standard_normal((c, k)).astype(dtype)
        z = np.full((r, k), np.nan, dtype=dtype, order="F")  # CasADi is column-major
        _Kernel(lib, f"mt_{r}_{c}_{k}", precision)(
            [np.asfortranarray(W), np.asfortranarray(A)], [z]
        )
        exact = W.astype(np.float64) @ A.astype(np.float64)
        bound = c * np.finfo(dtype).eps * (np.abs(W).astype(np.float64) @ np.abs(A))
        assert np.all(np.abs(z - exact) <= bound), f"{real}: {r}x{c} · {c}x{k}"


@pytest.mark.skipif(c_compiler() is None, reason="no C compiler")
def test_float_tanh_is_within_one_ulp_of_libm(tmp_path: Path) -> None:
    """The float build's ``casadi_tanh_float`` (``learning.export.codegen.FLOAT_TANH``)
    against libm's double tanh rounded to float (numpy's): within 1 ulp on every 37th
    float of [0, 12) and their negatives (3e7 values, across the small-argument cut at
    2⁻¹² and the clamp at 10); NaN stays NaN, ±inf gives ±1, −0 and subnormals keep
    their value; and the double build keeps libm's tanh."""
    import casadi as ca

    from learning.export.compiled import _Kernel

    size = 1 << 16
    z = ca.MX.sym("z", size)
    th = ca.Function("th", [z], [ca.tanh(z)])
    sources = {
        real: _rewritten(tmp_path, f"tanh_{real}", real, [th]) for real in ("float", "double")
    }
    assert "casadi_tanh_float(" in sources["float"] and " tanh(" not in sources["float"]
    assert "casadi_tanh_float" not in sources["double"] and "tanh(" in sources["double"]
    kernel = _Kernel(_load(tmp_path, "tanh_float", sources["float"]), "th", "float32")

    def tanh_c(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for lo in range(0, x.size, size):
            chunk = np.zeros(size, dtype=np.float32)
            chunk[: x.size - lo] = x[lo : lo + size]
            res = np.empty(size, dtype=np.float32)
            kernel([chunk], [res])
            out[lo : lo + size] = res[: x.size - lo]
        return out

    bits = np.arange(0, 0x41400000, 37, dtype=np.uint32)  # floats 0 ≤ x < 12
    x = bits.view(np.float32)
    x = np.concatenate([x, -x])
    got = tanh_c(x)
    want = np.tanh(x.astype(np.float64)).astype(np.float32)
    ulps = np.abs(got.view(np.int32).astype(np.int64) - want.view(np.int32).astype(np.int64))
    assert ulps.max() <= 1, f"{ulps.max()} ulp at x = {x[np.argmax(ulps)]!r}"
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 1e-40, -1e-45, 30.0, -1e30], np.float32)
    out = tanh_c(special)
    assert np.isnan(out[0]) and out[1] == 1.0 and out[2] == -1.0
    assert out[3] == 0.0 and np.signbit(out[3]) and out[4] == special[4] and out[5] == special[5]
    assert out[6] == 1.0 and out[7] == -1.0


def test_export_refuses_what_it_does_not_cover() -> None:
    ref = _filter()
    with pytest.raises(ProblemError, match="closed_form"):
        check_exportable(_filter(mode="qp"))
    with pytest.raises(ProblemError, match="NumpyDynamics"):
        wrapped = ICBFFilter(
            lambda x, u: ref.dynamics(x, u), ref.barrier, ref.law, dt=0.1, mode="closed_form"
        )
        check_exportable(wrapped)
    with pytest.raises(ProblemError, match="gamma"):
        check_exportable(_filter(gamma=lambda h: 2.0 * h))
    box = InputSetGuard(Box(-0.5 * np.ones(M), 0.5 * np.ones(M)))
    with pytest.raises(ProblemError, match="Ball"):
        check_exportable(
            ICBFFilter(ref.dynamics, ref.barrier, ref.law, dt=0.1, mode="closed_form", guards=[box])
        )
    with pytest.raises(ProblemError, match="ICBFFilter"):
        check_exportable(object())
    with pytest.raises(ProblemError, match="NumpyPolicy"):
        policy = ref.law.policy
        law = TrackingLaw(lambda x: policy(x), ref.dynamics, 10.0)
        check_exportable(ICBFFilter(ref.dynamics, ref.barrier, law, dt=0.1, mode="closed_form"))
    structured = NumpyStructuredBarrier(
        StructuredBarrier(_modules()[0], sf.Vehicle()), ref.dynamics
    )
    with pytest.raises(ProblemError, match="NumpyBarrier"):
        check_exportable(ICBFFilter(ref.dynamics, structured, ref.law, dt=0.1, mode="closed_form"))
    with pytest.raises(ProblemError, match="NumpyBarrier"):
        compile_filter(ICBFFilter(ref.dynamics, structured, ref.law, dt=0.1, mode="closed_form"))


def _tiny_run(folder: Path) -> Path:
    """A run folder with random networks (no training): run.json and models/."""
    from learning.checkpoints import save_network
    from learning.data import system_spec

    dyn, pol, bar = _modules(priority=(1,), h_shift=0.0)
    (folder / "models").mkdir(parents=True)
    for name, module in (("dynamics", dyn), ("policy", pol), ("barrier", bar)):
        save_network(module, folder / "models" / name)
    config = {
        "system": system_spec(sf.Vehicle()),
        "preset": "tiny",
        "seed": 0,
        "dt": 0.1,
        "gamma": 1.0,
        "gain": 10.0,
    }
    atomic_write_json(folder / "run.json", config)
    return folder


@needs_cc
@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_export_command_writes_a_folder_that_builds_and_agrees(tmp_path: Path) -> None:
    """``safefilter export RUN --out DIR --check``: C, header, README, example, Makefile;
    the example built by make agrees with the numpy filter (it exits 1 otherwise)."""
    from safefilter.commands.export import main

    run = _tiny_run(tmp_path / "run")
    out = tmp_path / "c"
    assert main([str(run), "--out", str(out), "--states", "8", "--check"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert {"icbf_filter.c", "icbf_filter.h", "README.md", "Makefile", "example.c"} <= set(names)
    source = (out / "icbf_filter.c").read_text()
    assert "#include <math.h>" in source and "Python.h" not in source
    assert "int icbf_step(" in (out / "icbf_filter.h").read_text()
    readme = (out / "README.md").read_text()
    assert "`hints_next`" in readme and "| arg[0] | `x` | 3 |" in readme
    ran = subprocess.run(["./example"], cwd=out, capture_output=True, text=True)
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert ran.stdout.count("state ") == 8


@needs_cc
def test_export_float_builds_and_stays_near(tmp_path: Path) -> None:
    """``real="float"``: every quantity float32; the example's tolerance is 1e-2."""
    if shutil.which("make") is None:
        pytest.skip("no make")
    ref = _filter(_modules(h_shift=0.0))
    export_filter(ref, tmp_path, real="float")
    assert "#define casadi_real float" in (tmp_path / "icbf_filter.h").read_text() or (
        "casadi_real float" in (tmp_path / "icbf_filter.c").read_text()
    )
    done = subprocess.run(["make", "-s", "run"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@needs_cc
def test_compiled_step_follows_the_goal_switching_shift(tmp_path: Path) -> None:
    """The deadlock supervisor's goal shift is read at every step, as the numpy law does."""
    ref = _filter(switching=True)
    fast = compile_filter(ref, tmp_path)
    switching = ref.law.policy
    x, u = _samples(90, 5)
    for k, subgoal in enumerate((None, np.array([0.3, 0.8]), np.array([1.2, -0.4]))):
        switching.set_goal(subgoal)
        found = _compare(ref, fast, x[30 * k : 30 * (k + 1)], u[30 * k : 30 * (k + 1)])
        assert found["worst"] <= 1e-12 and found["flips"] == 0


@needs_cc
def test_compiled_float32_step_stays_near_the_numpy_step(tmp_path: Path) -> None:
    """Every quantity a C float: next inputs within 1e-4 of numpy's where no guard
    decision flips, and flips rare."""
    ref = _filter(_modules(h_shift=0.05, steep=1.0), margin=0.05)
    fast = compile_filter(ref, tmp_path, precision="float32")
    x, u = _samples(300, 6, u_range=0.3)
    flips = 0
    for xi, ui in zip(x, u):
        a, ra = ref.step(xi, ui)
        b, rb = fast.step(xi, ui)
        assert b.dtype == np.float64 and np.all(np.isfinite(b))
        if rb.guarded != ra.guarded or np.max(np.abs(b - a)) > 1e-4:
            flips += 1
    assert flips <= 6
    with pytest.raises(ProblemError, match="precision"):
        compile_filter(ref, tmp_path, precision="float16")


@needs_cc
def test_compiled_filter_runs_under_the_deadlock_supervisor(tmp_path: Path) -> None:
    """A drop-in for the numpy filter: the same closed loop, supervisor included."""
    from safefilter.navigation.supervisor import DeadlockSupervisor
    from safefilter.simulation import simulate

    veh = sf.Vehicle()
    ref = _filter(switching=True)
    fast = compile_filter(ref, tmp_path)
    switching = ref.law.policy
    x0 = np.array([0.05, 0.1, 0.3])
    runs = []
    for filt in (ref, fast):
        filt.reset()
        switching.set_goal(None)
        supervisor = DeadlockSupervisor(veh, filt, switching, dt=0.1)
        runs.append(simulate(veh, supervisor, x0, horizon=4.0, dt=0.1))
    np.testing.assert_allclose(runs[1].states, runs[0].states, atol=1e-9)
    np.testing.assert_allclose(runs[1].inputs, runs[0].inputs, atol=1e-9)
