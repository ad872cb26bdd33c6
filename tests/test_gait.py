"""Human gait model, generated gait_data/, loaders, force model and GaitBank (mjx_guidedog.gait)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mjx_guidedog import paths  # noqa: E402
from mjx_guidedog.errors import GuidedogInputError  # noqa: E402
from mjx_guidedog.gait import dsp, external, force, generate, io, model, validation  # noqa: E402

G = dsp.G
CTRL_DT = 0.033


def _sim(speed, seconds=40.0, fs=100.0, params=None, seed=0):
    params = params or model.GaitParams(preferred_speed=1.25)
    v = np.full(int(seconds * fs), speed) if np.ndim(speed) == 0 else np.asarray(speed)
    return model.simulate(params, v, fs, np.random.default_rng(seed))


# --------------------------------------------------------------------------- model

@pytest.mark.parametrize("speed", [0.6, 1.2, 1.8])
def test_cadence_follows_speed_law(speed):
    assert model.step_frequency(1.4) == pytest.approx(0.87 + 0.74 * 1.4)
    a = _sim(speed)
    f = dsp.step_frequency_spectral(a[:, 2], 100.0)
    assert f == pytest.approx(0.87 + 0.74 * speed, rel=0.02)


def test_rms_in_reference_ranges_at_preferred_speed_and_rising_with_speed():
    p = model.GaitParams(preferred_speed=1.25)
    r_pref = dsp.rms(_sim(1.25, seconds=60.0, params=p))
    lo, hi = model.RMS_RANGE[:, 0], model.RMS_RANGE[:, 1]
    assert np.all(r_pref >= lo) and np.all(r_pref <= hi), r_pref
    rms = np.array([dsp.rms(_sim(v, params=p, seed=1)) for v in (0.6, 1.0, 1.4, 1.8)])
    assert np.all(np.diff(rms, axis=0) > 0), rms  # every axis rises with speed
    assert np.allclose(rms, model.rms_amplitude(p, np.array([0.6, 1.0, 1.4, 1.8])), rtol=0.1)


def test_generated_people_inside_reference_ranges():
    for i in range(generate.N_PEOPLE):
        p = generate.draw_params(np.random.default_rng([generate.DEFAULT_SEED, i]))
        r = np.asarray(p.rms_at_preferred)
        assert np.all(r >= model.RMS_RANGE[:, 0]) and np.all(r <= model.RMS_RANGE[:, 1])
        assert 1.05 <= p.preferred_speed <= 1.45 and 0.015 <= p.variability <= 0.035


def test_lateral_at_stride_frequency_vertical_fore_aft_at_step_frequency():
    speed = 1.3
    a = _sim(speed, seconds=60.0)
    f_step = float(model.step_frequency(speed))
    f_ml = dsp.spectral_peak(a[:, 1], 100.0, 0.4, 3.0)
    assert f_ml == pytest.approx(f_step / 2, rel=0.03)
    for j in (0, 2):  # fore-aft, vertical: step frequency dominates the stride frequency
        assert dsp.spectral_peak(a[:, j], 100.0, 0.4, 3.0) == pytest.approx(f_step, rel=0.03)
        assert dsp.band_power_ratio(a[:, j], 100.0, f_step / 2, f_step) < 0.3
    assert dsp.band_power_ratio(a[:, 1], 100.0, f_step / 2, f_step) > 2.0


def test_phase_integrates_frequency_through_speed_change():
    fs = 200.0
    speed = np.concatenate([np.full(2000, 0.6), generate._ramp(0.6, 1.7, fs), np.full(2000, 1.7)])
    p = model.GaitParams(variability=0.02)
    a, phase = model.simulate(p, speed, fs, np.random.default_rng(3), return_phase=True)
    inst = np.diff(phase) * fs  # stride frequency, Hz
    law = 0.5 * model.step_frequency(speed[:-1])
    assert np.all(np.abs(inst / law - 1) < 5 * p.variability)  # only the stride jitter
    assert np.max(np.abs(np.diff(inst))) < 0.01  # no jumps in frequency (Hz per sample)
    assert np.max(np.abs(np.diff(a, axis=0))) < 3.0  # no jumps in acceleration at 200 Hz


# --------------------------------------------------------------------------- generator and files

def test_generator_reproducible_from_seed():
    a = generate.generate_person(11, 2)
    b = generate.generate_person(11, 2)
    c = generate.generate_person(12, 2)
    d = generate.generate_person(11, 3)
    assert a.params == b.params
    np.testing.assert_array_equal(a.accel, b.accel)
    np.testing.assert_array_equal(a.speed, b.speed)
    assert a.params != c.params and a.params != d.params
    assert a.accel.shape != c.accel.shape or not np.allclose(a.accel, c.accel)


def test_protocol_is_camargo_like():
    tr = generate.generate_person(generate.DEFAULT_SEED, 0)
    assert 60.0 <= tr.time[-1] <= 120.0
    v = tr.speed
    assert 0.5 - 1e-9 <= v.min() and v.max() <= 1.85 + 1e-9
    plateaus = {round(float(x), 2) for x in v[np.r_[True, np.diff(v) == 0]]}
    assert {s for s in plateaus if np.sum(np.isclose(v, s)) > 5 * generate.FS} <= set(generate.SPEED_GRID)
    assert np.max(np.abs(np.diff(v))) * generate.FS < 0.3  # ramps, not steps (m/s^2)


@pytest.fixture(scope="module")
def gait_dir():
    d = paths.gait_dir()
    if not (d / "subjects.csv").is_file():
        pytest.fail("gait_data/ is missing: run python -m mjx_guidedog.gait.generate")
    return d


def test_files_match_generator(gait_dir):
    subjects = io.read_subjects(gait_dir / "subjects.csv")
    assert len(subjects) == generate.N_PEOPLE
    held = generate.heldout_indices(generate.DEFAULT_SEED, generate.N_PEOPLE, generate.N_HELDOUT)
    assert [s.id for s in subjects if s.split == "heldout"] == [generate.person_id(i) for i in held]
    index = 6
    tr = generate.generate_person(generate.DEFAULT_SEED, index)
    rec = io.load_gait_csv(gait_dir / f"{tr.id}.csv")
    assert rec.fs == pytest.approx(generate.FS)
    np.testing.assert_allclose(rec.accel, tr.accel, atol=6e-5)
    np.testing.assert_allclose(rec.speed, tr.speed, atol=6e-4)
    np.testing.assert_allclose(rec.time, tr.time, atol=6e-4)
    row = subjects[index]
    assert row.id == tr.id and row.mass_kg == pytest.approx(tr.params.mass_kg)
    assert row.preferred_speed == pytest.approx(tr.params.preferred_speed)
    total = sum(f.stat().st_size for f in gait_dir.iterdir())
    assert total < 8e6


def test_generate_cli_into_tmp(tmp_path, capsys):
    assert generate.main(["--out", str(tmp_path), "--people", "3", "--heldout", "1", "--seed", "5"]) == 0
    subjects = io.read_subjects(tmp_path / "subjects.csv")
    assert [s.split for s in subjects].count("heldout") == 1
    assert (tmp_path / "README.md").read_text().count("--seed 5") == 1
    assert generate.main(["--out", str(tmp_path), "--people", "3", "--heldout", "3"]) == 2
    assert "--heldout" in capsys.readouterr().err


# --------------------------------------------------------------------------- loaders

def _camargo_file(path, accel_walk, fs, units, extra=True):
    """Write walking-frame acceleration as a Camargo IMU CSV: sensor X up pitched 20 deg forward,
    Y right, Z forward-down (so forward = +Z), gravity added, in g or m/s^2."""
    th = np.radians(20.0)
    rows = np.array([[np.sin(th), 0.0, np.cos(th)], [0.0, -1.0, 0.0], [np.cos(th), 0.0, -np.sin(th)]])
    sensor = (accel_walk + np.array([0.0, 0.0, G])) @ rows.T
    if units == "g":
        sensor = sensor / G
    t = np.arange(len(sensor)) / fs
    cols = ["Header", "trunk_Accel_X", "trunk_Accel_Y", "trunk_Accel_Z"] + (["foot_Accel_X"] if extra else [])
    lines = [",".join(cols)]
    for ti, s in zip(t, sensor):
        vals = [f"{ti:.3f}"] + [f"{x:.6f}" for x in s] + (["0.5"] if extra else [])
        lines.append(",".join(vals))
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def walk_200hz():
    return _sim(1.2, seconds=30.0, fs=200.0, seed=5)


@pytest.mark.parametrize("units", ["g", "m/s^2"])
def test_camargo_loader_units_axes_resampling(tmp_path, walk_200hz, units):
    path = _camargo_file(tmp_path / "treadmill_01_01.csv", walk_200hz, 200.0, units)
    rec = external.load_camargo_csv(path, rate_hz=1.0 / CTRL_DT)
    assert rec.meta["units"] == units and rec.meta["forward_axis"] == "+Z"
    assert rec.meta["tilt_deg"] == pytest.approx(20.0, abs=0.5)
    assert rec.fs == pytest.approx(1.0 / CTRL_DT)
    expected = dsp.resample(walk_200hz, 200.0, 1.0 / CTRL_DT)
    assert rec.accel.shape == expected.shape
    for j in range(3):
        assert np.corrcoef(rec.accel[:, j], expected[:, j])[0, 1] > 0.99
    explicit = external.load_camargo_csv(path, forward_axis="+Z")
    assert explicit.fs == pytest.approx(200.0) and len(explicit.accel) == len(walk_200hz)
    np.testing.assert_allclose(explicit.accel, walk_200hz - walk_200hz.mean(0), atol=0.02)


def test_resample_low_passes_before_decimation():
    fs = 200.0
    t = np.arange(4000) / fs
    fast = np.sin(2 * np.pi * 20.0 * t)  # above the 15.15 Hz Nyquist of the control rate
    slow = np.sin(2 * np.pi * 2.0 * t)
    assert dsp.rms(dsp.resample(fast, fs, 1 / CTRL_DT)[20:-20]) < 0.01
    assert dsp.rms(dsp.resample(slow, fs, 1 / CTRL_DT)[20:-20]) == pytest.approx(np.sqrt(0.5), rel=0.01)


def test_project_csv_loader(gait_dir):
    rec = io.load_gait_csv(gait_dir / "P01.csv")
    assert rec.accel.shape[1] == 3 and rec.speed.shape == rec.time.shape
    assert np.all(np.abs(rec.accel.mean(0)) < 0.2)


@pytest.fixture(scope="module")
def shared():
    d = paths.shared_data_dir()
    if d is None or not (d / "gait").is_dir():
        pytest.skip("../shared/data/gait not available")
    return d


def test_mobgap_and_ipol_loaders(shared):
    mob = external.load_mobgap_csv(shared / validation.MOBGAP_FILE, bout=validation.MOBGAP_BOUT)
    assert mob.meta["units"] == "g" and mob.fs == 100.0
    assert 10 < mob.meta["tilt_deg"] < 30
    bout = mob.accel[slice(*validation.MOBGAP_BOUT)]
    assert np.all(np.abs(bout.mean(0)) < 1e-9)
    ipol = external.load_ipol(shared / validation.IPOL_FILE)
    assert ipol.meta["units"] == "m/s^2" and ipol.meta["dropped_packets"] > 0
    assert len(ipol.meta["heel_strikes"]) == 35 and ipol.meta["forward_axis"] == "-Z"
    assert 30 < ipol.meta["tilt_deg"] < 38
    # the documented axes are what the data-driven inference finds
    assert validation.inferred_forward_axes(shared) == {"mobgap": "+Z", "ipol": "-Z"}


def test_real_data_validation_thresholds(shared):
    for c in validation.validate(shared):
        assert abs(c.step_freq_err) <= validation.STEP_FREQ_TOL, (c.name, c.step_freq_rec, c.step_freq_model)
        assert abs(c.rms_err[2]) <= validation.RMS_TOL, (c.name, "vertical", c.rms_rec, c.rms_model)
        assert abs(c.rms_err[0]) <= validation.RMS_TOL, (c.name, "fore-aft", c.rms_rec, c.rms_model)
        assert c.passed


# --------------------------------------------------------------------------- bad input

GOOD_ROW = "0.000,0.1,0.2,0.3,1.2"


def _project_csv(tmp_path, text, name="P99.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD_PROJECT = {
    "missing column": ("time,fore_aft,lateral,treadmill_speed\n0,0,0,1\n0.005,0,0,1\n", "missing column"),
    "nan": (f"{','.join(io.COLUMNS)}\n{GOOD_ROW}\n0.005,nan,0.2,0.3,1.2\n", "NaN"),
    "non-monotonic": (f"{','.join(io.COLUMNS)}\n{GOOD_ROW}\n0.005,0,0,0,1\n0.003,0,0,0,1\n", "non-monotonic"),
    "unknown units": (f"{','.join(io.COLUMNS)}\n0,0.1,0.2,9.8,1.2\n0.005,0.1,0.2,9.7,1.2\n", "unknown units"),
    "empty": ("", "empty"),
    "header only": (f"{','.join(io.COLUMNS)}\n", "empty"),
    "malformed": (f"{','.join(io.COLUMNS)}\n{GOOD_ROW}\n0.005,abc,0,0,1\n", "malformed value"),
}


@pytest.mark.parametrize("case", sorted(BAD_PROJECT))
def test_project_csv_bad_input(tmp_path, case):
    text, phrase = BAD_PROJECT[case]
    path = _project_csv(tmp_path, text)
    with pytest.raises(GuidedogInputError) as e:
        io.load_gait_csv(path)
    assert e.value.source == str(path) and phrase in e.value.problem
    assert str(path) in str(e.value) and "\n" not in str(e.value)


CAMARGO_HEADER = "Header,trunk_Accel_X,trunk_Accel_Y,trunk_Accel_Z"
BAD_CAMARGO = {
    "missing column": ("Header,trunk_Accel_X,trunk_Accel_Y\n0,1,0\n0.005,1,0\n", "missing column"),
    "nan": (f"{CAMARGO_HEADER}\n0,1,0,0\n0.005,,0,0\n", "NaN"),
    "non-monotonic": (f"{CAMARGO_HEADER}\n0,1,0,0\n0.005,1,0,0\n0.005,1,0,0\n", "non-monotonic"),
    "unknown units": (f"{CAMARGO_HEADER}\n0,1000,0,0\n0.005,1000,0,0\n0.010,1000,0,0\n", "unknown units"),
    "empty": ("\n", "empty"),
}


@pytest.mark.parametrize("case", sorted(BAD_CAMARGO))
def test_camargo_bad_input(tmp_path, case):
    text, phrase = BAD_CAMARGO[case]
    path = tmp_path / "camargo.csv"
    path.write_text(text)
    with pytest.raises(GuidedogInputError) as e:
        external.load_camargo_csv(path, forward_axis="+Z")
    assert e.value.source == str(path) and phrase in e.value.problem and "\n" not in str(e.value)


def test_mobgap_ipol_subjects_bad_input(tmp_path):
    bad_mob = tmp_path / "mob.csv"
    bad_mob.write_text("samples,acc_x,acc_y\n0,1,0\n1,1,0\n")
    with pytest.raises(GuidedogInputError, match="missing column") as e:
        external.load_mobgap_csv(bad_mob)
    assert e.value.source == str(bad_mob)
    bad_ipol = tmp_path / "x_lb.txt"
    bad_ipol.write_text("PacketCounter\tAcc_X\tAcc_Y\tAcc_Z\n0\t9.8\t0\t0\n")
    with pytest.raises(GuidedogInputError, match="Acquisition frequency") as e:
        external.load_ipol(bad_ipol)
    assert e.value.source == str(bad_ipol)
    bad_ipol.write_text("Acquisition frequency: 100 Hz\nPacketCounter\tAcc_X\tAcc_Y\tAcc_Z\n0\t0.2\t0\t0\n1\t0.2\t0\t0\n")
    with pytest.raises(GuidedogInputError, match="unknown units"):
        external.load_ipol(bad_ipol)
    subj = tmp_path / "subjects.csv"
    subj.write_text("id,mass_kg,height_m,preferred_speed,variability,split\nP01,70,1.7,1.2,0.02,test\n")
    with pytest.raises(GuidedogInputError, match="split") as e:
        io.read_subjects(subj)
    assert e.value.source == str(subj)


# --------------------------------------------------------------------------- force model and bank

@pytest.fixture(scope="module")
def bank(gait_dir):
    from mjx_guidedog.gait import load_bank

    return load_bank("train", dt=CTRL_DT, gait_dir=gait_dir)


def test_default_force_in_plausible_band(bank):
    acc = np.asarray(bank.accel)
    for p in range(acc.shape[0]):
        n = int(bank.length[p])
        st = force.force_stats(acc[p, :n], float(bank.mass[p]))
        assert force.PLAUSIBLE_PEAK_N[0] <= st["peak_norm"] <= force.PLAUSIBLE_PEAK_N[1], st
        assert force.PLAUSIBLE_RMS_N[0] <= st["rms_norm"] <= force.PLAUSIBLE_RMS_N[1], st
        raw = force.force_stats(acc[p, :n], float(bank.mass[p]), gain=1.0)
        assert raw["peak_axis"][2] > 122.0  # why a gain is needed: raw vertical peak > robot weight


def test_bank_shapes_and_splits(bank, gait_dir):
    from mjx_guidedog.gait import bank_ids, load_bank

    train, held, every = bank_ids("train", gait_dir), bank_ids("heldout", gait_dir), bank_ids("all", gait_dir)
    assert not set(train) & set(held) and sorted(train + held) == sorted(every)
    assert len(train) == 8 and len(held) == 2
    p, t = bank.accel.shape[:2]
    assert bank.accel.shape == (p, t, 3) and bank.speed.shape == (p, t) and p == len(train)
    assert bank.length.shape == (p,) and bank.mass.shape == (p,) and bank.dt == CTRL_DT
    assert str(bank.accel.dtype) == "float32" and str(bank.length.dtype) == "int32"
    assert str(bank.mass.dtype) == "float32" and str(bank.speed.dtype) == "float32"
    n0 = int(bank.length[0])
    assert int(bank.length.max()) == t and np.all(np.asarray(bank.accel[0, n0:]) == 0)
    assert 60.0 / CTRL_DT * 0.99 <= int(bank.length.min())
    one = load_bank([held[0]], dt=CTRL_DT, gait_dir=gait_dir)
    assert one.accel.shape[0] == 1
    with pytest.raises(GuidedogInputError, match="unknown split"):
        load_bank("test", gait_dir=gait_dir)
    with pytest.raises(GuidedogInputError, match="unknown subject"):
        load_bank(["P77"], gait_dir=gait_dir)


def test_force_at_jit_vmap_wraparound(bank):
    import jax
    import jax.numpy as jnp

    from mjx_guidedog.gait import DEFAULT_GAIN, DEFAULT_MASK, force_at

    fn = jax.jit(jax.vmap(force_at, in_axes=(None, 0, 0, None, None)))
    persons = jnp.array([0, 1, 2, 0], dtype=jnp.int32)
    idx = jnp.array([0, 17, 500, 3], dtype=jnp.int32)
    f = np.asarray(fn(bank, persons, idx, DEFAULT_GAIN, DEFAULT_MASK))
    assert f.shape == (4, 3) and f.dtype == np.float32
    acc, mass = np.asarray(bank.accel), np.asarray(bank.mass)
    expected = DEFAULT_GAIN * mass[np.asarray(persons), None] * acc[np.asarray(persons), np.asarray(idx)]
    np.testing.assert_allclose(f, expected * DEFAULT_MASK, rtol=1e-5, atol=1e-5)
    wrapped = np.asarray(fn(bank, persons, idx + bank.length[persons], DEFAULT_GAIN, DEFAULT_MASK))
    np.testing.assert_allclose(wrapped, f, rtol=1e-6)
    # traced gain and mask (e.g. randomised per env)
    g = jax.jit(jax.vmap(force_at, in_axes=(None, None, None, 0, 0)))
    masks = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    fm = np.asarray(g(bank, 1, 17, jnp.array([0.05, 0.1]), masks))
    assert fm[0, 1] == 0 and fm[0, 2] == 0 and fm[1, 0] == 0
    assert fm[1, 2] == pytest.approx(2 * f[1, 2], rel=1e-5)
