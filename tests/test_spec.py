"""The system spec: round trips, the generator, and validation messages that name the field."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from core import generate as cli
from core.bler import block_error_rate
from core.spec import (DEFAULT_GAIN_LEVELS, GAIN_LEVEL_PRESETS, TRANSITION_GAIN_LEVELS, Channel,
                       Plant, Radio, SystemSpec, error_summary, gain_levels_preset, generate,
                       load_spec)
from core.stability import stability_report

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def spec() -> SystemSpec:
    return generate(3, 2, seed=0)


@pytest.fixture
def raw(spec) -> dict:
    """A fresh, valid, JSON-shaped dict to break."""
    return json.loads(spec.to_json())


# ------------------------------------------------------------------------ round trips


def test_json_round_trip(spec):
    again = SystemSpec.from_json(spec.to_json())
    assert again == spec
    assert again.model_dump() == spec.model_dump()
    assert SystemSpec.from_json(spec.to_json(indent=2)) == spec


def test_save_load_round_trip_is_atomic(spec, tmp_path):
    path = tmp_path / "sys.json"
    path.write_text("old contents")
    spec.save(path)
    assert SystemSpec.load(path) == spec
    assert load_spec(str(path)) == spec
    assert [p.name for p in tmp_path.iterdir()] == ["sys.json"]  # no temp file left behind
    np.testing.assert_array_equal(SystemSpec.load(path).transitions_array, spec.transitions_array)


def test_save_failure_leaves_the_old_file_and_no_temp(spec, tmp_path, monkeypatch):
    path = tmp_path / "sys.json"
    path.write_text("old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        spec.save(path)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["sys.json"]


def test_properties_and_cached_read_only_arrays(spec):
    assert (spec.n_sensors, spec.n_channels, spec.n_levels) == (3, 2, 8)
    assert spec.radio.p_max_w == pytest.approx(0.19952623, rel=1e-7)
    assert spec.radio.noise_w == pytest.approx(1e-9)
    g, t = spec.gain_levels_array, spec.transitions_array
    assert g.shape == (8,) and t.shape == (3, 2, 8, 8) and t.dtype == np.float64
    assert spec.transitions_array is t  # computed once
    assert not t.flags.writeable and not g.flags.writeable
    mats = spec.plant_matrices()
    assert len(mats) == 3 and all(len(x) == 4 for x in mats)
    assert mats[0][0].shape == (2, 2) and not mats[0][0].flags.writeable
    with pytest.raises(ValidationError):
        spec.radio = Radio(p_max_dbm=10)  # frozen: the caches cannot go stale
    other = spec.model_copy(update={"channel": Channel(
        gain_levels=list(DEFAULT_GAIN_LEVELS[:2]),
        transitions=[[[[1.0, 0.0], [0.0, 1.0]]] * 2] * 3)})
    assert other.transitions_array.shape == (3, 2, 2, 2)  # the copy does not reuse the cache


# ---------------------------------------------------------------------------- generator


def test_generate_is_deterministic_for_a_seed():
    a, b = generate(4, 3, seed=42), generate(4, 3, seed=42)
    assert a == b and a.to_json() == b.to_json()
    assert generate(4, 3, seed=43) != a
    # the global RNG is neither used nor disturbed
    np.random.seed(0)
    first = np.random.random()
    np.random.seed(0)
    generate(4, 3, seed=42)
    assert np.random.random() == first


@pytest.mark.parametrize("n, m, seed", [(10, 5, 0), (6, 3, 1), (1, 1, 2), (50, 25, 3)])
def test_generated_systems_are_stable_with_table_ii_defaults(n, m, seed):
    spec = generate(n, m, seed=seed)
    assert (spec.n_sensors, spec.n_channels, spec.n_levels) == (n, m, 8)
    assert spec.radio == Radio()
    assert (spec.radio.p_max_dbm, spec.radio.noise_dbm, spec.radio.rate,
            spec.radio.blocklength) == (23.0, -60.0, 2.0, 200)
    assert tuple(spec.channel.gain_levels) == DEFAULT_GAIN_LEVELS
    np.testing.assert_allclose(DEFAULT_GAIN_LEVELS, 10.0 ** np.arange(-8, 0), rtol=1e-15)
    np.testing.assert_allclose(spec.transitions_array.sum(-1), 1.0, atol=1e-12)
    for a, c, w, v in spec.plant_matrices():
        assert a.shape == (2, 2)
        for x in (c, w, v):
            np.testing.assert_array_equal(x, np.eye(2))
        assert 1.0 <= np.max(np.abs(np.linalg.eigvals(a))) < 1.3 + 1e-12
    report = stability_report(spec)
    assert report.sufficient and report.sufficient_value < 1


def test_generate_options_and_failure():
    spec = generate(2, 1, seed=5, state_dim=3, rho_range=(1.1, 1.1),
                    gain_levels=[1e-8, 1e-6], radio=Radio(p_max_dbm=20))
    assert spec.plant_matrices()[0][0].shape == (3, 3)
    assert spec.radio.p_max_dbm == 20 and spec.channel.gain_levels == [1e-8, 1e-6]
    np.testing.assert_allclose(stability_report(spec).rho, [1.1, 1.1], rtol=1e-12)
    with pytest.raises(ValueError, match="sufficient stability condition in 5 tries"):
        generate(10, 1, seed=0, rho_range=(50.0, 60.0), max_tries=5)
    with pytest.raises(ValueError, match="strictly increasing"):
        generate(2, 1, seed=0, gain_levels=[1e-6, 1e-8])
    with pytest.raises(ValueError, match="n_sensors"):
        generate(0, 1, seed=0)


# --------------------------------------------------------------------------- validation


def _set(path, value):
    """Mutator: set raw[path...] = value."""
    def mutate(d):
        *head, last = path
        for p in head:
            d = d[p]
        d[last] = value
    return mutate


def _plant(A, C, W, V):
    return _set(["plants", 0], {"A": A, "C": C, "W": W, "V": V})


I2 = [[1.0, 0.0], [0.0, 1.0]]
ROW8 = [1 / 8] * 8

BAD = {
    "non-square A": (_set(["plants", 1, "A"], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
                     "plants.1.A", "must be square, got 2x3"),
    "ragged A": (_set(["plants", 0, "A"], [[1.0, 0.0], [1.0]]), "plants.0.A", "ragged"),
    "C columns": (_set(["plants", 2, "C"], [[1.0, 0.0, 0.0]]), "plants.2.C", "must have 2 columns"),
    "W shape": (_set(["plants", 0, "W"], [[1.0]]), "plants.0.W", "must be 2x2"),
    "V shape": (_set(["plants", 0, "V"], [[1.0]]), "plants.0.V", "must be 2x2"),
    "non-symmetric W": (_set(["plants", 0, "W"], [[1.0, 0.5], [0.0, 1.0]]), "plants.0.W",
                        "must be symmetric"),
    "non-PSD W": (_set(["plants", 1, "W"], [[1.0, 0.0], [0.0, -0.1]]), "plants.1.W",
                  "must be positive semidefinite"),
    "non-PD V": (_set(["plants", 2, "V"], [[1.0, 0.0], [0.0, 0.0]]), "plants.2.V",
                 "must be positive definite"),
    "undetectable (A, C)": (_plant([[2.0, 0.0], [0.0, 0.5]], [[0.0, 1.0]], I2, [[1.0]]),
                            "plants.0.C", "not detectable"),
    "no Kalman filter": (_plant(I2, I2, [[0.0, 0.0], [0.0, 0.0]], I2), "plants.0.W",
                         "steady-state Kalman filter"),
    "NaN in A": (_set(["plants", 1, "A", 0, 1], math.nan), "plants.1.A.0.1", "finite"),
    "inf in V": (_set(["plants", 0, "V", 1, 1], math.inf), "plants.0.V.1.1", "finite"),
    "NaN probability": (_set(["channel", "transitions", 0, 1, 2, 3], math.nan),
                        "channel.transitions.0.1.2.3", "finite"),
    "NaN gain": (_set(["channel", "gain_levels", 2], math.nan), "channel.gain_levels.2", "finite"),
    "inf radio": (_set(["radio", "p_max_dbm"], math.inf), "radio.p_max_dbm", "finite"),
    "non-stochastic row": (_set(["channel", "transitions", 0, 1, 2], [0.1] * 8),
                           "channel.transitions.0.1.2", "row sums to 0.8"),
    "negative probability": (_set(["channel", "transitions", 2, 0, 5], [1.25, -0.25] + [0.0] * 6),
                             "channel.transitions.2.0.5.1", "negative probability -0.25"),
    "wrong N in transitions": (lambda d: d["channel"]["transitions"].pop(),
                               "channel.transitions", "has 2 sensor entries but there are 3"),
    "mismatched H": (lambda d: d["channel"]["gain_levels"].pop(),
                     "channel.transitions.0.0", "must be 7x7 (H = len(gain_levels) = 7), got 8x8"),
    "ragged transition matrix": (_set(["channel", "transitions", 1, 1, 3], ROW8[:7]),
                                 "channel.transitions.1.1", "got a ragged list of rows"),
    "M differs between sensors": (lambda d: d["channel"]["transitions"][1].pop(),
                                  "channel.transitions.1", "has 1 channels but"),
    "no channels": (_set(["channel", "transitions"], [[], [], []]), "channel.transitions.0",
                    "at least one channel"),
    "non-increasing gain levels": (_set(["channel", "gain_levels", 3], 1e-6),
                                   "channel.gain_levels.3", "strictly increasing"),
    "non-positive gain": (_set(["channel", "gain_levels", 0], 0.0), "channel.gain_levels.0",
                          "must be positive"),
    "huge gain": (_set(["channel", "gain_levels", 7], 1e31), "channel.gain_levels.7",
                  "must be in [1e-30, 1e+30], got 1e+31"),
    "huge plant entry": (_set(["plants", 0, "A", 0, 0], 1e7), "plants.0.A.0.0",
                         "less than or equal to 1000000"),
    "blocklength 0": (_set(["radio", "blocklength"], 0), "radio.blocklength", "greater than 0"),
    "negative rate": (_set(["radio", "rate"], -1.0), "radio.rate", "greater than 0"),
    "unknown key": (_set(["radio", "pmax"], 3.0), "radio.pmax", "Extra inputs"),
    "wrong type": (_set(["plants", 0, "A", 0, 0], "x"), "plants.0.A.0.0", "valid number"),
    "no plants": (_set(["plants"], []), "plants", "at least 1"),
    "missing channel": (lambda d: d.pop("channel"), "channel", "Field required"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_spec_is_rejected_naming_the_field(raw, case):
    mutate, path, detail = BAD[case]
    mutate(raw)
    with pytest.raises(ValidationError) as info:
        SystemSpec.model_validate(raw)
    err = info.value
    first = err.errors()[0]
    assert first["msg"].startswith(f"{path}: "), first["msg"]
    assert detail in first["msg"]
    assert ".".join(map(str, first["loc"])) == path  # the machine-readable loc agrees
    assert f"{path}: " in str(err)
    assert error_summary(err).startswith(f"{path}: ")
    # the same through JSON text (Python's json writes NaN / Infinity tokens)
    with pytest.raises(ValidationError) as info:
        SystemSpec.from_json(json.dumps(raw))
    assert info.value.errors()[0]["msg"] == first["msg"]


def test_detectable_with_an_unobservable_stable_mode_is_accepted():
    Plant(A=[[0.5, 0.0], [0.0, 2.0]], C=[[0.0, 1.0]], W=I2, V=[[1.0]])
    Plant(A=[[1.2, 1.0], [0.0, 1.2]], C=[[1.0, 0.0]], W=I2, V=[[1.0]])  # Jordan block, observable
    with pytest.raises(ValidationError, match="not detectable"):
        Plant(A=[[1.2, 1.0], [0.0, 1.2]], C=[[0.0, 1.0]], W=I2, V=[[1.0]])


def test_standalone_models_name_their_own_fields():
    with pytest.raises(ValidationError) as info:
        Plant(A=[[1.0, 2.0]], C=I2, W=I2, V=I2)
    assert info.value.errors()[0]["msg"] == "A: must be square, got 1x2"
    with pytest.raises(ValidationError, match="gain_levels.1: gain levels must be strictly"):
        Channel(gain_levels=[1.0, 1.0], transitions=[[[[1.0, 0.0], [0.0, 1.0]]]])


def test_nested_in_another_model_still_validates(raw):
    from pydantic import BaseModel

    class Card(BaseModel):
        system: SystemSpec

    raw["plants"][0]["V"] = [[1.0, 0.0], [0.0, -1.0]]
    with pytest.raises(ValidationError) as info:
        Card(system=raw)
    e = info.value.errors()[0]
    assert e["loc"][:4] == ("system", "plants", 0, "V")
    assert "must be positive definite" in e["msg"]


def test_row_sum_tolerance(raw):
    raw["channel"]["transitions"][0][0][0] = [1 / 8 + 5e-7] + ROW8[1:]
    SystemSpec.model_validate(raw)  # within 1e-6
    raw["channel"]["transitions"][0][0][0] = [1 / 8 + 5e-6] + ROW8[1:]
    with pytest.raises(ValidationError, match="row sums to"):
        SystemSpec.model_validate(raw)


# ------------------------------------------------------------------- channel families


def test_transition_levels_are_one_decade_log_spaced():
    assert np.array_equal(np.array(TRANSITION_GAIN_LEVELS), np.logspace(-8, -7, 8))
    assert GAIN_LEVEL_PRESETS == {"paper": DEFAULT_GAIN_LEVELS,
                                  "transition": TRANSITION_GAIN_LEVELS}
    assert gain_levels_preset("paper") == DEFAULT_GAIN_LEVELS
    assert gain_levels_preset("transition") == TRANSITION_GAIN_LEVELS


def test_transition_error_rates_at_p_max_with_table_ii_radio():
    radio = Radio()  # 23 dBm, -60 dBm, blocklength 200, rate 2
    snr = np.array(TRANSITION_GAIN_LEVELS) * radio.p_max_w / radio.noise_w  # 2.0 ... 20.0
    eps = block_error_rate(snr, radio.blocklength, radio.rate)
    # Measured: 0.999993, 0.805, 2.6e-3, 1.7e-11, 1.1e-26, ... 7.3e-122 (DESIGN: 1.0, 0.81,
    # 0.003, then 0): only the bottom three levels are uncertain.
    assert eps[0] > 0.99
    assert 0.7 < eps[1] < 0.9
    assert 1e-4 < eps[2] < 1e-2
    assert np.all(eps[3:] < 1e-6)
    assert np.all(np.diff(eps) < 0)


def test_generate_transition_family_is_valid_stable_and_deterministic():
    spec = generate(10, 5, seed=0, gain_levels="transition")
    assert spec.channel.gain_levels == list(TRANSITION_GAIN_LEVELS)
    assert (spec.n_sensors, spec.n_channels, spec.n_levels) == (10, 5, 8)
    assert SystemSpec.from_json(spec.to_json()) == spec
    assert stability_report(spec).sufficient is True
    assert generate(10, 5, seed=0, gain_levels="transition") == spec
    # The same as passing the levels themselves; "paper" is the default.
    assert generate(10, 5, seed=0, gain_levels=np.logspace(-8, -7, 8)) == spec
    assert generate(10, 5, seed=0, gain_levels="paper") == generate(10, 5, seed=0)


@pytest.mark.parametrize("name", ["Transition", "table2", ""])
def test_unknown_gain_level_preset_is_rejected(name):
    with pytest.raises(ValueError, match="^gain_levels: must be one of 'paper', 'transition' "
                                         "or a sequence of gains, got ") as info:
        generate(3, 2, seed=0, gain_levels=name)
    assert repr(name) in str(info.value)
    with pytest.raises(ValueError, match="^gain_levels: "):
        gain_levels_preset(name)


# -------------------------------------------------------------------------------- CLI


def _run(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "core.generate", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)


def test_cli_generate_and_check_via_subprocess(tmp_path):
    out = tmp_path / "sys.json"
    proc = _run("--sensors", "10", "--channels", "5", "--seed", "0", "-o", str(out),
                cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert SystemSpec.load(out) == generate(10, 5, seed=0)
    assert "sufficient" in proc.stdout and "holds" in proc.stdout
    bad = json.loads(out.read_text())
    bad["plants"][3]["A"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    proc = _run("--check", "bad.json", cwd=tmp_path)
    assert proc.returncode == 1
    assert proc.stderr.strip() == "error: bad.json: plants.3.A: must be square, got 2x3"
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_cli_in_process_paths(tmp_path, capsys, spec):
    path = tmp_path / "s.json"
    spec.save(path)
    assert cli.main(["--check", str(path)]) == 0
    assert "Stability (Proposition 1)" in capsys.readouterr().out
    assert cli.main(["--check", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sufficient"] is True
    missing = tmp_path / "missing.json"
    with pytest.raises(SystemExit) as info:
        cli.main(["--check", str(missing)])
    assert info.value.code == f"error: {missing}: No such file or directory"
    (tmp_path / "broken.json").write_text('{"radio": ')
    with pytest.raises(SystemExit) as info:
        cli.main(["--check", str(tmp_path / "broken.json")])
    err = info.value.code
    assert err.startswith(f"error: {tmp_path / 'broken.json'}: ") and "Invalid JSON" in err
    assert len(err.splitlines()) == 1
    with pytest.raises(SystemExit, match="^error: no system"):
        cli.main(["--sensors", "10", "--channels", "1", "--rho-min", "50", "--rho-max", "60",
                  "--max-tries", "3", "-o", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit) as info:
        cli.main(["--sensors", "3"])
    assert info.value.code == 2


def test_cli_channels_preset_transition(tmp_path, capsys):
    out = tmp_path / "t.json"
    assert cli.main(["--sensors", "10", "--channels", "5", "--channels-preset", "transition",
                     "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    spec = SystemSpec.load(out)
    assert spec.channel.gain_levels == list(TRANSITION_GAIN_LEVELS)
    assert spec == generate(10, 5, seed=0, gain_levels="transition")
    assert cli.main(["--sensors", "3", "--channels", "2", "-o", str(tmp_path / "p.json")]) == 0
    assert SystemSpec.load(tmp_path / "p.json").channel.gain_levels == list(DEFAULT_GAIN_LEVELS)
    with pytest.raises(SystemExit) as info:
        cli.main(["--sensors", "3", "--channels", "2", "--channels-preset", "nope", "-o",
                  str(tmp_path / "n.json")])
    assert info.value.code == 2
    assert "--channels-preset" in capsys.readouterr().err
