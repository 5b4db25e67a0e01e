"""Bounded solver caches and clear errors (no huge allocations) on bad run files."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from solvers import ICBFProblem, closed_form
from solvers.exceptions import ProblemError

# --------------------------------------------------------------------- cvxpy model cache


def _plain_problems(count: int, rng: np.random.Generator) -> list[ICBFProblem]:
    """One row, ``m`` inputs, m = 1..count: ``count`` different structures."""
    return [
        ICBFProblem(rng.standard_normal(m) + 0.5, rng.standard_normal())
        for m in range(1, count + 1)
    ]


def _reference(prob: ICBFProblem) -> np.ndarray:
    return np.asarray(closed_form(prob.p[0], float(prob.q[0])))


def test_cvxpy_keeps_at_most_max_models_and_still_matches_the_closed_form() -> None:
    pytest.importorskip("cvxpy")
    from solvers.backends.cvxpy_ import MAX_MODELS, CvxpyBackend

    backend = CvxpyBackend()
    assert backend.max_models == MAX_MODELS
    rng = np.random.default_rng(0)
    problems = _plain_problems(MAX_MODELS + 8, rng)
    for prob in problems:
        sol = backend.solve(prob)
        assert sol.optimal, (sol.status, sol.message)
        np.testing.assert_allclose(sol.v, _reference(prob), atol=1e-6)
        assert len(backend._models) <= MAX_MODELS
    assert len(backend._models) == MAX_MODELS
    # the most recent structures are the ones kept
    assert list(backend._models) == [p.structure for p in problems[-MAX_MODELS:]]


def test_cvxpy_cache_evicts_the_least_recently_used_structure() -> None:
    pytest.importorskip("cvxpy")
    from solvers.backends.cvxpy_ import CvxpyBackend

    backend = CvxpyBackend(max_models=3)
    a, b, c, d = _plain_problems(4, np.random.default_rng(1))
    for prob in (a, b, c, a, d):  # a is used again before d comes, so b goes
        sol = backend.solve(prob)
        np.testing.assert_allclose(sol.v, _reference(prob), atol=1e-6)
    assert set(backend._models) == {a.structure, c.structure, d.structure}
    # an evicted structure is rebuilt and still solved right
    sol = backend.solve(b)
    np.testing.assert_allclose(sol.v, _reference(b), atol=1e-6)
    assert len(backend._models) == 3 and b.structure in backend._models
    with pytest.raises(ValueError, match="max_models"):
        CvxpyBackend(max_models=0)


def test_cvxpy_bounded_cache_agrees_with_another_backend_on_bounded_problems() -> None:
    pytest.importorskip("cvxpy")
    from solvers import solve
    from solvers.backends.cvxpy_ import CvxpyBackend

    backend = CvxpyBackend(max_models=2)
    rng = np.random.default_rng(2)
    for _ in range(3):
        for m in (2, 3, 4):
            q = rng.standard_normal(2)
            q[0] = -abs(q[0])  # v = 0 meets the hard row: feasible within the bounds
            prob = ICBFProblem(
                p=rng.standard_normal((2, m)),
                q=q,
                soft=[False, True],
                v_lb=-2 * np.ones(m),
                v_ub=2 * np.ones(m),
                slack_weight=50.0,
                slack_mode="penalty",
            )
            ours, ref = backend.solve(prob), solve(prob, "quadprog")
            assert ours.optimal and ref.optimal, (ours.message, ref.message)
            np.testing.assert_allclose(ours.v, ref.v, atol=1e-5)
            np.testing.assert_allclose(ours.slack, ref.slack, atol=1e-5)
            assert len(backend._models) <= 2


# --------------------------------------------------------------------- network files

torch = pytest.importorskip("torch")

from helpers import tiny_preset  # noqa: E402

from learning.checkpoints import load_network, read_run_config, save_network  # noqa: E402
from learning.networks import BarrierNet, build_network  # noqa: E402


def _saved_barrier(tmp_path):
    torch.manual_seed(0)
    net = BarrierNet(3, 2, hidden=(8, 8), angle_indices=(2,))
    save_network(net, tmp_path / "barrier")
    return tmp_path / "barrier.json"


def _edit_arch(meta_path, **changes) -> None:
    meta = json.loads(meta_path.read_text())
    meta["architecture"].update(changes)
    meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("hidden", [[-5], [0, 8], [8, -1], ["8", 8], [8.5, 8], [True, 8]])
def test_a_non_positive_or_non_integer_width_names_the_file_and_field(tmp_path, hidden) -> None:
    meta_path = _saved_barrier(tmp_path)
    _edit_arch(meta_path, hidden=hidden)
    with pytest.raises(ProblemError, match=r"barrier\.json.*hidden\[\d\].*positive integer"):
        load_network(tmp_path / "barrier")


def test_huge_widths_fail_against_the_weights_before_allocating(tmp_path, monkeypatch) -> None:
    meta_path = _saved_barrier(tmp_path)
    built: list[dict[str, Any]] = []

    def spy(arch: dict[str, Any]) -> Any:
        built.append(arch)
        return build_network(arch)

    monkeypatch.setattr("learning.checkpoints.build_network", spy)
    for hidden in ([10_000_000, 10_000_000], [1e7, 1e7], [8, 10_000_000]):
        _edit_arch(meta_path, hidden=hidden)
        with pytest.raises(ProblemError, match=r"barrier\.json.*hidden"):
            load_network(tmp_path / "barrier")
    assert built == []


def test_a_width_or_layer_count_that_disagrees_with_the_weights_says_what_was_expected(
    tmp_path,
) -> None:
    meta_path = _saved_barrier(tmp_path)
    _edit_arch(meta_path, hidden=[8, 16])
    with pytest.raises(ProblemError, match=r"barrier\.json.*hidden\[1\].*\(16, 8\).*\(8, 8\)"):
        load_network(tmp_path / "barrier")
    _edit_arch(meta_path, hidden=[8])
    with pytest.raises(ProblemError, match=r"barrier\.json.*hidden.*does not match.*missing"):
        load_network(tmp_path / "barrier")
    _edit_arch(meta_path, hidden=[8, 8])  # restored: it loads again
    assert isinstance(load_network(tmp_path / "barrier"), BarrierNet)


def test_bad_dimensions_in_the_json_name_the_field(tmp_path) -> None:
    meta_path = _saved_barrier(tmp_path)
    _edit_arch(meta_path, state_dim=-3)
    with pytest.raises(ProblemError, match=r"barrier\.json.*state_dim"):
        load_network(tmp_path / "barrier")
    _edit_arch(meta_path, state_dim=3, angle_indices=[7])
    with pytest.raises(ProblemError, match=r"barrier\.json.*angle_indices"):
        load_network(tmp_path / "barrier")


def test_build_network_rejects_bad_widths_with_problem_error() -> None:
    arch = BarrierNet(3, 2, hidden=(4,)).architecture()
    with pytest.raises(ProblemError, match=r"hidden\[0\]"):
        build_network({**arch, "hidden": [-5]})


# --------------------------------------------------------------------- run.json


def _run_json(tmp_path, **changes):
    config = {
        "system": {"name": "vehicle"},
        "dt": 0.05,
        "gamma": 1.0,
        "gain": 2.0,
        "seed": 0,
        **changes,
    }
    (tmp_path / "run.json").write_text(json.dumps(config))


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", "abc"), ("seed", "x"), ("dt", None), ("gain", [1]), ("seed", 1.5), ("seed", -1)],
)
def test_a_bad_run_json_value_names_the_file_and_field(tmp_path, field, value) -> None:
    _run_json(tmp_path, **{field: value})
    with pytest.raises(ProblemError, match=rf"run\.json.*{field}"):
        read_run_config(tmp_path)


def test_a_good_run_json_reads_back(tmp_path) -> None:
    _run_json(tmp_path)
    assert read_run_config(tmp_path)["gamma"] == 1.0


# --------------------------------------------------------------------- data files


@pytest.mark.parametrize("keep_shards", [True, False])
def test_a_truncated_merged_data_set_is_made_again(tmp_path, keep_shards) -> None:
    import shutil

    from learning.data import generate_data, load_dataset
    from safefilter import Vehicle

    torch.set_num_threads(1)
    vehicle, tiny = Vehicle(), tiny_preset()
    kw: dict[str, Any] = dict(seed=3, workers=1, progress=False, datasets=("D_F", "D_h"))
    paths = generate_data(tmp_path, vehicle, tiny, **kw)
    good = {name: load_dataset(path) for name, path in paths.items()}
    for name in ("D_F", "D_h"):
        data = paths[name].read_bytes()
        paths[name].write_bytes(data[: len(data) // 2])
        with pytest.raises(ProblemError):
            load_dataset(paths[name])
    if not keep_shards:
        shutil.rmtree(tmp_path / "data" / "shards")
    again = generate_data(tmp_path, vehicle, tiny, **kw)
    for name in ("D_F", "D_h"):
        back = load_dataset(again[name])
        assert sorted(back) == sorted(good[name])
        for key in back:
            np.testing.assert_array_equal(back[key], good[name][key])


def test_a_merged_data_set_whose_shapes_disagree_with_its_metadata_is_made_again(
    tmp_path,
) -> None:
    from learning.data import generate_data, load_dataset
    from safefilter import Vehicle
    from solvers.atomic_io import atomic_savez

    vehicle, tiny = Vehicle(), tiny_preset()
    kw: dict[str, Any] = dict(seed=3, workers=1, progress=False, datasets=("D_h",))
    path = generate_data(tmp_path, vehicle, tiny, **kw)["D_h"]
    good = load_dataset(path)
    atomic_savez(path, **{k: v[:5] for k, v in good.items()})  # readable but short
    back = load_dataset(generate_data(tmp_path, vehicle, tiny, **kw)["D_h"])
    np.testing.assert_array_equal(back["states"], good["states"])
