"""Specification of the gain-file format: firmware_py.gainfile (loader) and gains.gainfile (writer)."""
import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_py.gainfile import GainFileError, load_gain_file, validate
from firmware_py.realization import METHODS
from gains.gainfile import build_gain_file, write_gain_file
from gains.paper import K_AEM, L_AEM, paper_file_name, paper_gain_files
from plant_sim.model import PAPER_MODEL

GAINS = Path(__file__).resolve().parent.parent / "gains"
COMMITTED = {m: GAINS / paper_file_name(m, 1000) for m in METHODS}


@pytest.fixture(scope="module")
def docs():
    return {m: json.loads(p.read_text()) for m, p in COMMITTED.items()}


def _rejects(doc, field, *words, **kw):
    with pytest.raises(GainFileError) as info:
        validate(doc, "bad.json", **kw)
    msg = str(info.value)
    assert f"field {field}:" in msg, msg
    assert "bad.json" in msg and "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.mark.parametrize("method", METHODS)
def test_the_committed_file_loads_at_1000_hz(method):
    gf = load_gain_file(COMMITTED[method], expected_rate_hz=1000)
    assert gf.method == method
    assert gf.rate_hz == 1000.0 and gf.h == 1e-3
    assert gf.discrete.Phi.shape[0] == gf.discrete.Phi.shape[1] == len(gf.doc["discrete"]["states"])
    assert np.max(np.abs(np.linalg.eigvals(gf.discrete.Phi))) == pytest.approx(
        gf.doc["discrete"]["spectral_radius"], rel=1e-12)
    assert gf.u_max_v == 24.0


def test_wrong_shape_names_the_field(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["continuous"]["L"] = d["continuous"]["L"][:4]
    _rejects(d, "continuous.L", "expected shape 5x2, got 4x2")
    d = copy.deepcopy(docs["sf-smc"])
    d["discrete"]["Phi"] = [row[:-1] for row in d["discrete"]["Phi"]]
    _rejects(d, "discrete.Phi", "expected shape 7x7")
    d = copy.deepcopy(docs["aem-dsmc"])
    d["plant"]["B"] = [[0.0]] * 4
    _rejects(d, "plant.B", "expected shape 5x1")


def test_ragged_rows_name_the_field(docs):
    d = copy.deepcopy(docs["lqr-smo"])
    d["continuous"]["N_C"][2] = d["continuous"]["N_C"][2][:2]
    _rejects(d, "continuous.N_C", "different lengths")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_entry_names_the_field_and_the_entry(docs, bad):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["continuous"]["K"][0][3] = bad
    _rejects(d, "continuous.K[0][3]", "not a finite number")


def test_non_finite_entry_written_as_json_nan_is_refused_by_the_loader(docs, tmp_path):
    d = copy.deepcopy(docs["pole-placement"])
    d["discrete"]["Phi"][1][2] = math.nan
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(d))            # Python writes the token NaN, which json.loads accepts
    with pytest.raises(GainFileError, match=r"field discrete\.Phi\[1\]\[2\]: NaN is not a number"):
        load_gain_file(p)


def test_a_quoted_number_is_refused_as_an_entry(docs):
    # np.array(..., dtype=float) silently turns "5.4412" into 5.4412
    d = copy.deepcopy(docs["aem-dsmc"])
    d["continuous"]["K"][0][0] = "5.4412"
    _rejects(d, "continuous.K", "numbers")


def test_a_boolean_is_refused_as_an_entry(docs):
    # np.array(..., dtype=float) silently turns true into 1.0
    d = copy.deepcopy(docs["aem-dsmc"])
    d["plant"]["C"][0][0] = True
    _rejects(d, "plant.C", "numbers")


def test_unknown_method_names_the_field_and_the_valid_ones(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["method"] = "pid"
    _rejects(d, "method", "'pid' is unknown", "aem-dsmc, sf-smc, lqr-smo, pole-placement")


def test_wrong_schema_is_refused(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["schema"] = "dsmc-gains/2"
    _rejects(d, "schema", "dsmc-gains/1")


def test_h_inconsistent_with_rate_names_discrete_h(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["discrete"]["h"] = 0.002
    _rejects(d, "discrete.h", "does not match rate_hz 1000")


def test_file_for_another_rate_than_the_loop_names_discrete_rate_hz(docs):
    _rejects(copy.deepcopy(docs["aem-dsmc"]), "discrete.rate_hz", "1000 Hz", "500 Hz", expected_rate_hz=500)


def test_consistently_relabelled_rate_is_caught_by_the_phi_check(docs):
    d = copy.deepcopy(docs["pole-placement"])
    d["discrete"]["rate_hz"], d["discrete"]["h"] = 500.0, 0.002
    _rejects(d, "discrete.Phi", "inconsistent with the continuous gains at h = 0.002 s")


def test_one_perturbed_entry_of_phi_is_refused(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["discrete"]["Phi"][5][2] *= 1.0 + 1e-4
    _rejects(d, "discrete.Phi", "inconsistent")


def test_one_perturbed_continuous_gain_makes_the_stored_phi_inconsistent(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["continuous"]["K"][0][1] *= 1.001
    _rejects(d, "discrete.Phi", "inconsistent")


def test_perturbed_gamma_s_is_refused(docs):
    d = copy.deepcopy(docs["lqr-smo"])
    d["discrete"]["Gamma_s"][0][0] += 1e-3
    _rejects(d, "discrete.Gamma_s", "inconsistent")


def test_rounding_noise_far_below_the_tolerance_is_accepted(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["discrete"]["Phi"][5][2] *= 1.0 + 1e-12
    validate(d, "ok.json")


@pytest.mark.parametrize("method, dotted", [
    ("aem-dsmc", "continuous.rho"), ("aem-dsmc", "continuous.L"), ("sf-smc", "continuous.tau"),
    ("lqr-smo", "continuous.R_s"), ("aem-dsmc", "discrete.Phi"), ("aem-dsmc", "discrete.Gamma_s"),
    ("aem-dsmc", "discrete.h"), ("aem-dsmc", "limits.u_max_v"), ("aem-dsmc", "setpoint.u_r_per_m"),
    ("aem-dsmc", "plant.A"),
])
def test_missing_field_is_named(docs, method, dotted):
    d = copy.deepcopy(docs[method])
    parent, leaf = dotted.rsplit(".", 1)
    node = d
    for part in parent.split("."):
        node = node[part]
    del node[leaf]
    _rejects(d, dotted, "missing")


def test_non_positive_rho_is_refused(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["continuous"]["rho"] = -1.0
    _rejects(d, "continuous.rho", "> 0")


def test_setpoint_that_is_not_an_equilibrium_is_refused(docs):
    d = copy.deepcopy(docs["aem-dsmc"])
    d["setpoint"]["u_r_per_m"] *= 2
    _rejects(d, "setpoint.u_r_per_m", "equilibrium")


def test_not_json_is_refused_with_the_position(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text('{"schema": "dsmc-gains/1",\n "method": }')
    with pytest.raises(GainFileError, match=r"broken\.json: field method: not valid JSON \(line 2, column 12"):
        load_gain_file(p)


def test_json_that_is_not_an_object_is_refused(tmp_path):
    p = tmp_path / "list.json"
    p.write_text("[1, 2]")
    with pytest.raises(GainFileError, match="field <root>: must be an object"):
        load_gain_file(p)


def test_missing_file_is_a_gain_file_error(tmp_path):
    with pytest.raises(GainFileError, match="cannot be read"):
        load_gain_file(tmp_path / "nope.json")


def _build():
    return build_gain_file("aem-dsmc", PAPER_MODEL, {"K": K_AEM, "L": L_AEM, "rho": 1600.0}, 1000.0)


def test_a_written_file_is_reproducible_byte_for_byte(tmp_path, monkeypatch):
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    a = write_gain_file(_build(), tmp_path / "a.json").read_bytes()
    b = write_gain_file(_build(), tmp_path / "b.json").read_bytes()
    assert a == b
    assert json.loads(a)["provenance"]["created"] is None


def test_created_comes_from_source_date_epoch(monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert _build()["provenance"]["created"] == "2023-11-14T22:13:20Z"


def test_a_written_file_loads_back_to_the_same_matrices(tmp_path):
    doc = _build()
    gf = load_gain_file(write_gain_file(doc, tmp_path / "x.json"), expected_rate_hz=1000)
    np.testing.assert_allclose(gf.discrete.Phi, np.array(doc["discrete"]["Phi"]), rtol=0, atol=1e-12)
    assert gf.continuous["rho"] == 1600.0


def _assert_same(a, b, where="$", scale=0.0):
    """Equal to 1e-12 of each value, or of the largest in its list: a value computed as zero (the real
    part of a closed-loop eigenvalue on the imaginary axis) is round-off of the order of its
    neighbours times the machine epsilon, and that differs with the CPU the BLAS runs on
    (2026-12-23: 4.0e-14 committed on an Intel host, 4.9e-14 on an AMD one, in a list whose largest is 1.75e4)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        here = max((abs(x) for x in a if isinstance(x, float)), default=0.0)
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]", here)
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-12, abs=max(1e-15, 1e-12 * scale)), where
    else:
        assert a == b, where


def test_the_committed_files_equal_a_fresh_paper_gain_files_1000(docs, monkeypatch):
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    fresh = paper_gain_files(1000.0)
    assert set(fresh) == set(METHODS)
    for m in METHODS:
        # through JSON, as written; floats to 1e-12 so a different BLAS cannot fail it
        _assert_same(json.loads(json.dumps(fresh[m], indent=1)), docs[m], m)


def test_the_rate_given_as_int_or_float_makes_the_same_file(monkeypatch):
    # provenance.inputs_sha256 must not depend on whether the caller wrote 1000 or 1000.0
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    a = build_gain_file("aem-dsmc", PAPER_MODEL, {"K": K_AEM, "L": L_AEM, "rho": 1600.0}, 1000)
    b = build_gain_file("aem-dsmc", PAPER_MODEL, {"K": K_AEM, "L": L_AEM, "rho": 1600.0}, 1000.0)
    assert a["provenance"]["inputs_sha256"] == b["provenance"]["inputs_sha256"]
