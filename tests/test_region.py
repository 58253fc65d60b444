"""Operating region (paper §5.2.2 steps 1–3): NMPC run, fit, Sobol + Iman–Conover, the file."""

import json
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import distil_jax as dj
from distil_jax import cli
from distil_jax.column import Column
from distil_jax.disturbances import SequenceSettings
from distil_jax.errors import UserInputError
from distil_jax.measurements import NoiseModel
from distil_jax.progress import AbstractProgressMeter, Progress
from distil_jax.region import (
    REGION_FORMAT_VERSION,
    ColumnCoordinates,
    RegionFit,
    RegionSettings,
    StateCoordinates,
    build_region,
    fit_region,
    iman_conover,
    load_region,
    plot_region_violin,
    region_coordinates,
    sample_noise,
    sample_region,
    sample_truncated_mvn,
    save_region,
    spearman_from_pearson,
)

PAPER_REGION = Path(__file__).resolve().parents[1] / "results" / "paper" / "region" / "region.npz"


def _spearman(X):
    return stats.spearmanr(X).statistic


def _check_ic(points, marginals, corr, mean, std, truncation=3.0):
    # Each marginal is exactly a permutation of the Sobol-mapped values ...
    for j in range(points.shape[1]):
        np.testing.assert_array_equal(np.sort(points[:, j]), np.sort(marginals[:, j]))
    # ... all points lie within ±3σ of the mean ...
    assert np.all(points >= mean - truncation * std) and np.all(points <= mean + truncation * std)
    # ... and the rank correlation is the Gaussian copula's (6/π) arcsin(ρ/2) within 0.05.
    err = np.abs(_spearman(points) - spearman_from_pearson(corr))
    np.fill_diagonal(err, 0.0)
    assert err.max() < 0.05, err.max()
    return err.max()


def test_iman_conover_induces_target_rank_correlation():
    k = 8
    idx = np.arange(k)
    sign = np.array([1, 1, 1, -1, 1, 1, -1, 1])  # negative correlations too (still SPD)
    C = np.outer(sign, sign) * 0.9 ** np.abs(idx[:, None] - idx[None, :])
    mean, std = np.linspace(340, 350, k), np.linspace(0.1, 1.0, k)
    cov = C * np.outer(std, std)
    rng = np.random.default_rng(0)
    points, marginals, corr = sample_truncated_mvn(mean, cov, 1000, 3.0, rng)
    np.testing.assert_allclose(corr, C, atol=1e-12)
    _check_ic(points, marginals, C, mean, std)
    # Without Iman–Conover the Sobol columns are nearly uncorrelated: the test above can fail.
    assert np.abs(_spearman(marginals) - spearman_from_pearson(C)).max() > 0.5
    # Marginals are the truncated-normal quantiles of the Sobol points: inside (−3σ, 3σ), with
    # the truncated normal's standard deviation.
    sd_trunc = stats.truncnorm.std(-3, 3)
    np.testing.assert_allclose(marginals.std(axis=0, ddof=1) / std, sd_trunc, rtol=5e-3)


def test_iman_conover_validates_inputs():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 3))
    with pytest.raises(ValueError, match=r"target_corr must have shape \(3, 3\)"):
        iman_conover(X, np.eye(2), rng)
    with pytest.raises(ValueError, match="more points than variables"):
        iman_conover(X[:3], np.eye(3), rng)
    with pytest.raises(ValueError, match="positive definite"):
        iman_conover(X, np.ones((3, 3)) * 2 - np.eye(3), rng)
    with pytest.raises(ValueError, match="2-D array"):
        iman_conover(X[:, 0], np.eye(1), rng)


def test_noise_set_is_per_measurement_truncated_normal_without_correlation():
    nm = NoiseModel(Column())
    eta = sample_noise(nm, 1000, np.random.default_rng(3))
    std, bound = np.asarray(nm.std), np.asarray(nm.bound)
    assert eta.shape == (1000, 30)
    assert np.all(np.abs(eta) <= bound)
    expected_sd = std * np.array(
        [stats.truncnorm.std(-b / s, b / s) for s, b in zip(std, bound, strict=True)]
    )
    np.testing.assert_allclose(eta.std(axis=0), expected_sd, rtol=0.02)
    np.testing.assert_allclose(eta.mean(axis=0), 0.0, atol=0.05 * std.max())
    rs = _spearman(eta)
    np.fill_diagonal(rs, 0.0)
    assert np.abs(rs).max() < 0.1


def test_fit_keeps_samples_from_the_sequence_start():
    col = Column()
    t = np.arange(0, 40.5, 0.5)
    z = np.tile(np.asarray(col.equimolar_state()), (t.size, 1))
    rng = np.random.default_rng(0)
    z[t >= 15, :25] = 0.5 + 0.01 * rng.normal(size=((t >= 15).sum(), 25))
    z[t < 15, :25] = 0.9  # a "start-up" far away: must not enter the fit
    fit, kept = fit_region(col, t, z, keep_from=15.0)
    np.testing.assert_array_equal(kept, t >= 15)
    T = np.asarray(col.temperatures(z[kept]))
    np.testing.assert_allclose(fit.T_mean, T.mean(axis=0))
    np.testing.assert_allclose(fit.T_cov, np.cov(T, rowvar=False))
    with pytest.raises(ValueError, match="fewer than 2 trajectory samples"):
        fit_region(col, t, z, keep_from=100.0)


def test_a_box_past_a_boiling_point_is_cut_there():
    # A fit whose ±3σ box leaves [T_bL, T_bH] on both end trays (a purer column than the
    # paper's, as Skogestad's column A is): compositions stay in [0, 1], each cut marginal is the
    # normal truncated at the boiling point, and the coordinates inside keep their ±3σ box.
    col = Column()
    T_mean = np.asarray(col.temperatures(col.steady_state()))
    T_std = np.full(25, 0.3)
    T_std[[0, 24]] = [0.2, 0.2]  # 3σ = 0.6 K > the 0.13 K / 0.17 K to the boiling points
    fit = RegionFit(
        T_mean=T_mean,
        T_cov=np.diag(T_std**2),
        M_mean=np.full(25, 0.5),
        M_cov=np.eye(25) * 1e-4,
        truncation=3.0,
    )
    out = sample_region(col, fit, 500, 1)
    x, T = out["initial_states"][:, :25], out["T_points"]
    assert np.all((x >= 0) & (x <= 1))
    T_bL, T_bH = float(col.T_bL), float(col.T_bH)
    assert T_mean[0] + 3 * T_std[0] > T_bH and T_mean[24] - 3 * T_std[24] < T_bL
    assert T[:, 0].max() <= T_bH and T[:, 0].max() > T_bH - 0.01
    assert T[:, 24].min() >= T_bL and T[:, 24].min() < T_bL + 0.01
    # The cut marginals are the truncated normals on [μ − 3σ, T_bH] and [T_bL, μ + 3σ]:
    a, b = -3.0, (T_bH - T_mean[0]) / T_std[0]
    assert stats.kstest((T[:, 0] - T_mean[0]) / T_std[0], stats.truncnorm(a, b).cdf).pvalue > 0.01
    a, b = (T_bL - T_mean[24]) / T_std[24], 3.0
    assert (
        stats.kstest((T[:, 24] - T_mean[24]) / T_std[24], stats.truncnorm(a, b).cdf).pvalue > 0.01
    )
    inner = T[:, 1:24]
    assert np.all(np.abs(inner - T_mean[1:24]) <= 3 * T_std[1:24])
    assert np.all(np.abs(inner - T_mean[1:24]).max(axis=0) > 2.5 * T_std[1:24])
    # A non-positive holdup inside the box is still refused.
    bad = RegionFit(T_mean, np.diag(T_std**2), np.full(25, 0.01), np.eye(25) * 1e-4, 3.0)
    with pytest.raises(ValueError, match="non-positive holdup"):
        sample_region(col, bad, 100, 1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_points": 1}, "n_points must be an integer >= 2"),
        ({"truncation": 0.0}, "truncation must be > 0"),
        ({"keep_from": -1.0}, "keep_from must be >= 0"),
        ({"sample_time": 0.0}, "sample_time must be > 0"),
    ],
)
def test_bad_region_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RegionSettings(**kwargs)


# --------------------------------------------------------------------------- end to end (quick)
@pytest.fixture(scope="module")
def quick_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("region")
    rc = cli.main(["region", "--out", str(out), "--quick", "--seed", "5", "--no-progress"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def region(quick_dir):
    return load_region(quick_dir / "region.npz", Column())


def test_cli_region_writes_everything(quick_dir, capsys):
    for name in (
        "region.npz",
        "region.json",
        "train_sequence.csv",
        "violin.png",
        "disturbances.png",
    ):
        assert (quick_dir / name).stat().st_size > 0
    assert (quick_dir / "violin.png").read_bytes()[:4] == b"\x89PNG"
    meta = json.loads((quick_dir / "region.json").read_text())
    assert meta["seed"] == 5 and meta["quick"] is True
    assert meta["format_version"] == REGION_FORMAT_VERSION
    assert meta["nmpc"]["n_points_horizon"] == 41
    # A second run without --force refuses before simulating anything.
    rc = cli.main(["region", "--out", str(quick_dir), "--quick", "--no-progress"])
    assert rc == 2
    assert "--force" in capsys.readouterr().err


def test_cli_region_bad_arguments(tmp_path, capsys):
    rc = cli.main(["region", "--out", str(tmp_path), "--seed", "-1", "--quick"])
    assert rc == 2 and "--seed must be an integer in [0, 2**32)" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    rc = cli.main(["region", "--out", str(f), "--quick"])
    assert rc == 2 and "is not a directory" in capsys.readouterr().err


def test_region_run_and_fit(region):
    tr = region.trajectory
    meta = region.metadata
    assert meta["nmpc"]["summary"]["n_failures"] == 0 and tr.solve_success.all()
    assert tr.t[0] == 0.0 and tr.t[-1] == float(region.sequence.t_end)
    np.testing.assert_array_equal(tr.kept, tr.t >= 15.0)
    assert tr.solve_seconds.shape == tr.t.shape and np.all(tr.solve_iterations >= 1)
    # The fit is the sample mean/covariance of the kept samples.
    T = np.asarray(Column().temperatures(tr.z[tr.kept]))
    np.testing.assert_allclose(region.fit.T_mean, T.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(region.fit.M_cov, np.cov(tr.z[tr.kept, 25:], rowvar=False))
    # Under the NMPC the product ends stay close to their specifications (the region is small).
    assert abs(region.fit.T_mean[0] - (357.4 - 0.01 * 15.5)) < 0.1
    assert np.all(region.fit.T_std < 1.5)


def test_region_points_iman_conover_and_conversion(region):
    f = region.fit
    # The Sobol-mapped marginal values (before reordering) of the same seed.
    again = sample_region(Column(), f, 1000, region.metadata["sampling_seed"])
    _check_ic(region.T_points, again["T_marginals"], region.T_target_corr, f.T_mean, f.T_std)
    _check_ic(region.M_points, again["M_marginals"], region.M_target_corr, f.M_mean, f.M_std)
    # The target is the fitted correlation (regularised only where not positive definite).
    C = f.T_cov / np.outer(f.T_std, f.T_std)
    assert np.abs(region.T_target_corr - C).max() < 1e-3
    col = Column()
    X = region.initial_states
    assert X.shape == (1000, 50) and region.noise.shape == (1000, 30)
    np.testing.assert_allclose(
        X[:, :25], np.asarray(col.compositions_from_temperatures(region.T_points)), atol=1e-14
    )
    np.testing.assert_array_equal(X[:, 25:], region.M_points)
    assert np.all((X[:, :25] >= 0) & (X[:, :25] <= 1)) and np.all(X[:, 25:] > 0)
    assert np.all(np.abs(region.noise) <= np.asarray(NoiseModel(col).bound))


def test_region_sampling_is_seeded(region):
    col = Column()
    a = sample_region(col, region.fit, 1000, 5)
    np.testing.assert_array_equal(a["initial_states"], region.initial_states)
    np.testing.assert_array_equal(a["noise"], region.noise)
    b = sample_region(col, region.fit, 1000, 6)
    assert not np.array_equal(b["initial_states"], a["initial_states"])
    # Same marginals' support, different order and different Sobol scramble.
    _check_ic(
        b["T_points"], b["T_marginals"], b["T_target_corr"], region.fit.T_mean, region.fit.T_std
    )


def test_save_load_round_trip_and_no_overwrite(region, tmp_path):
    p = tmp_path / "r.npz"
    save_region(p, region)
    back = load_region(p)
    np.testing.assert_array_equal(back.initial_states, region.initial_states)
    np.testing.assert_array_equal(back.noise, region.noise)
    np.testing.assert_array_equal(back.fit.T_cov, region.fit.T_cov)
    np.testing.assert_array_equal(
        np.asarray(back.sequence.values), np.asarray(region.sequence.values)
    )
    assert back.metadata["seed"] == region.metadata["seed"]
    before = p.read_bytes()
    with pytest.raises(FileExistsError, match="force=True"):
        save_region(p, region)
    assert p.read_bytes() == before
    save_region(p, region, force=True)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.npz"]  # no temporary left behind


def test_load_region_errors(region, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_region(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(UserInputError, match="not a region file"):
        load_region(junk)
    p = tmp_path / "r.npz"
    save_region(p, region)
    with np.load(p) as npz:
        data = {k: npz[k] for k in npz.files}

    def variant(name, **changes):
        q = tmp_path / name
        d = {**data, **changes}
        d = {k: v for k, v in d.items() if v is not None}
        np.savez(q, **d)
        return q

    with pytest.raises(UserInputError, match="missing noise"):
        load_region(variant("a.npz", noise=None))
    meta = json.loads(str(data["metadata"]))
    with pytest.raises(UserInputError, match="format_version 99 is not supported"):
        load_region(variant("b.npz", metadata=np.array(json.dumps({**meta, "format_version": 99}))))
    with pytest.raises(UserInputError, match=r"noise must have shape \(1000, 30\)"):
        load_region(variant("c.npz", noise=data["noise"][:, :29]))
    with pytest.raises(
        UserInputError, match=r"initial_states must have shape \(N, 2n\) = \(N, 50\)"
    ):
        load_region(variant("e.npz", initial_states=data["initial_states"][:, :49]))
    bad = data["initial_states"].copy()
    bad[0, 0] = np.nan
    with pytest.raises(UserInputError, match="initial_states contains non-finite"):
        load_region(variant("d.npz", initial_states=bad))
    with pytest.raises(UserInputError, match="25-stage column; the column has 41 stages"):
        load_region(p, Column(n_stages=41, feed_stage=21))


def test_the_committed_region_is_reproduced_from_its_run():
    # The fit of the committed NMPC run and the points of its sampling seed, recomputed. The
    # points agree up to round-off: the sorted values of every coordinate to 1e-12, and all but
    # a few entries exactly (a last-bit change can swap two near-equal Iman–Conover ranks).
    col = Column()
    region = load_region(PAPER_REGION, col)
    tr = region.trajectory
    fit, kept = fit_region(col, tr.t, tr.z, keep_from=15.0, truncation=3.0)
    np.testing.assert_array_equal(kept, tr.kept)
    for name in ("T_mean", "T_cov", "M_mean", "M_cov"):
        np.testing.assert_allclose(getattr(fit, name), getattr(region.fit, name), rtol=1e-12)
    pts = sample_region(col, region.fit, region.n_points, region.metadata["sampling_seed"])
    for name in ("initial_states", "noise", "T_points", "M_points"):
        got, want = pts[name], getattr(region, name)
        np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-12)
        assert np.mean(got == want) > 0.99, name
    np.testing.assert_array_equal(pts["T_target_corr"], region.T_target_corr)


# --------------------------------------------------------------------------- any plant
class Cascade(dj.AbstractPlant):
    """Two gravity-drained tanks in series: the first is fed q, its outflow k·d·√h1 feeds the
    second, which drains k·√h2."""

    state_names: ClassVar[tuple[str, ...]] = ("h1", "h2")
    input_names: ClassVar[tuple[str, ...]] = ("q",)
    disturbance_names: ClassVar[tuple[str, ...]] = ("valve",)
    measurement_names: ClassVar[tuple[str, ...]] = ("h1", "h2", "valve")
    # Inputs and disturbances: nominal, min, max.
    u_nominal: ClassVar[np.ndarray] = np.array([0.5])
    u_min: ClassVar[np.ndarray] = np.array([0.0])
    u_max: ClassVar[np.ndarray] = np.array([1.0])
    d_nominal: ClassVar[np.ndarray] = np.array([1.0])
    d_min: ClassVar[np.ndarray] = np.array([0.8])
    d_max: ClassVar[np.ndarray] = np.array([1.2])
    k: float = 0.5

    def dynamics(self, z, u, d, ops):
        out1 = self.k * d[0] * ops.sqrt(z[0])
        return ops.concat([u[0] - out1, out1 - self.k * ops.sqrt(z[1])])

    def outputs(self, z, d, ops):
        return ops.concat([z[0], z[1], d[0]])

    def cost(self, z, u, ops):
        return (z[1] - 1.0) ** 2

    def is_physical(self, z):
        return jnp.all(jnp.isfinite(z)) & jnp.all(z > 0)

    def initial_state(self):
        return jnp.asarray([1.0, 1.0])


class HoldNominal:
    """An NMPC stand-in for the cascade: holds u_nominal and records one 'solve' per sample."""

    sample_time, horizon, n_intervals = 0.5, 1.0, 2

    def __init__(self, plant):
        self.u = np.asarray(plant.u_nominal)
        self.reset()

    def reset(self):
        self.stats = []

    def __call__(self, t, z, y, d):
        self.stats.append(SimpleNamespace(wall_time=0.0, iterations=1, success=True))
        return self.u

    def summary(self):
        return {"n_solves": len(self.stats), "n_failures": 0}


class CountingMeter(AbstractProgressMeter):
    def __init__(self):
        self.total, self.ticks = None, 0

    def start(self, total, desc, unit="it", initial=0):
        meter = self
        meter.total = total

        class Ticks(Progress):
            def update(self, n=1, **postfix):
                meter.ticks += n

        return Ticks()


@pytest.fixture(scope="module")
def cascade_region():
    plant = Cascade()
    meter = CountingMeter()
    region = build_region(
        plant,
        seed=3,
        sequence_settings=SequenceSettings(n_changes=10),
        settings=RegionSettings(n_points=64),
        nmpc=HoldNominal(plant),
        progress=meter,
    )
    return plant, region, meter


def test_a_user_plant_gets_one_normal_over_its_states(cascade_region):
    plant, region, meter = cascade_region
    tr, f = region.trajectory, region.fit
    assert meter.total == tr.t.size - 1 and meter.ticks == meter.total
    np.testing.assert_allclose(f.T_mean, tr.z[tr.kept].mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(f.T_cov, np.cov(tr.z[tr.kept], rowvar=False), rtol=1e-12)
    assert f.M_mean.shape == (0,) and f.M_cov.shape == (0, 0) and region.M_points.shape == (64, 0)
    assert f.T_cov[0, 1] != 0.0  # the two levels move together: Iman–Conover has work to do
    X = region.initial_states
    assert X.shape == (64, 2) and np.all(X > 0)
    assert np.all(np.abs(X - f.T_mean) <= 3 * f.T_std)
    np.testing.assert_array_equal(X, region.T_points)
    np.testing.assert_array_equal(region.noise, np.zeros((64, 3)))  # the plant has no noise
    assert region.metadata["plant"]["state_names"] == ["h1", "h2"]
    assert "column" not in region.metadata
    fig = plot_region_violin(region, plant=plant)
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["h1", "h2"]


def test_a_user_plant_region_file(cascade_region, region, tmp_path):
    plant, cascade, _ = cascade_region
    p = save_region(tmp_path / "cascade.npz", cascade)
    back = load_region(p, plant)
    np.testing.assert_array_equal(back.initial_states, cascade.initial_states)
    np.testing.assert_array_equal(back.fit.T_cov, cascade.fit.T_cov)
    assert back.fit.M_mean.shape == (0,)
    with pytest.raises(UserInputError, match="not for a column: its 2 states"):
        load_region(p, Column())
    column_file = save_region(tmp_path / "column.npz", region)
    with pytest.raises(UserInputError, match=r"plant with 50 states; the plant \(Cascade\) has 2"):
        load_region(column_file, plant)
    with pytest.raises(ValueError, match="plant with 50 states"):
        plot_region_violin(region, plant=plant)


def test_a_sampled_state_outside_the_plant_is_refused():
    plant = Cascade()
    fit = RegionFit(np.array([0.05, 1.0]), np.diag([0.1, 0.01]), np.zeros(0), np.zeros((0, 0)), 3.0)
    with pytest.raises(ValueError, match=r"outside the physical state space \(point \d+"):
        sample_region(plant, fit, 64, 0)


def test_region_coordinates_per_plant(monkeypatch):
    assert isinstance(region_coordinates(Column()), ColumnCoordinates)
    assert isinstance(region_coordinates(Cascade()), StateCoordinates)
    with pytest.raises(TypeError, match="plant must be an AbstractPlant"):
        region_coordinates(object())
    # A plant's own region_coordinates() is used (and checked).
    mine = StateCoordinates(Cascade())
    monkeypatch.setattr(Cascade, "region_coordinates", lambda self: mine, raising=False)
    assert region_coordinates(Cascade()) is mine
    monkeypatch.setattr(Cascade, "region_coordinates", lambda self: None)
    with pytest.raises(TypeError, match=r"region_coordinates\(\) must return"):
        region_coordinates(Cascade())
