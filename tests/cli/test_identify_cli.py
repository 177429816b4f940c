"""model.json round trip and bad files; ``host identify`` end to end through the CLI."""

import json

import numpy as np
import pytest

from host.cli import main
from host.errors import HostError
from host.files import modelfile
from host.files.runlog import RunLogWriter
from host.identify import PAPER_DEN as DEN
from host.identify import PAPER_NUM as NUM
from host.identify import prbs_run


def _model(**over):
    fields = dict(num=tuple(NUM), den=tuple(DEN), sample_rate_hz=200.0, operating_point_duty=0.5,
                  operating_point_rpm=0.91, fit_estimation_percent=99.0,
                  fit_validation_percent=98.9, num_std=(0.002, 0.03),
                  den_std=(0.0, 0.003, 0.003, 0.015), dc_gain_std=0.003,
                  source={"file": "run.csv"})
    fields.update(over)
    return modelfile.Model(**fields)


def test_round_trip(tmp_path):
    path = tmp_path / "model.json"
    model = _model()
    modelfile.write_model(path, model)
    back = modelfile.read_model(path)
    assert back == model
    doc = json.loads(path.read_text())
    assert doc["version"] == 2 and doc["dc_gain"] == pytest.approx(NUM[-1] / DEN[-1])
    assert len(doc["poles"]) == 3 and all(len(p) == 2 for p in doc["poles"])


def test_round_trip_without_uncertainty(tmp_path):
    path = tmp_path / "model.json"
    modelfile.write_model(path, _model(num_std=None, den_std=None, dc_gain_std=None))
    assert modelfile.read_model(path).num_std is None


def _edited(tmp_path, edit):
    doc = modelfile.to_dict(_model())
    edit(doc)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("edit, reason", [
    (lambda d: d.update(version=3), "version 3"),
    (lambda d: d.update(version=True), "version True"),
    (lambda d: d.update(format="other"), "not an ebike-tune-model"),
    (lambda d: d.update(den=[2.0, 1.0, 5.0, 0.5]), "not monic|do not match"),
    (lambda d: d.update(num=[1.0, 2.0, 3.0, 4.0]), "len\\(num\\) < len\\(den\\)"),
    (lambda d: d["poles"].pop(), "3 \\[re, im\\] pairs"),
    (lambda d: d.update(dc_gain=5.0), "dc_gain does not match"),
    (lambda d: d.update(sample_rate_hz=0), "sample_rate_hz 0 Hz is outside"),
    (lambda d: d["operating_point"].pop("rpm"), "operating_point.rpm"),
    (lambda d: d["uncertainty"].update(num_std=[1.0]), "lengths differ"),
    (lambda d: d.update(input={"name": "current", "unit": "A"}), "input is"),
])
def test_invalid_content_is_refused(tmp_path, edit, reason):
    with pytest.raises(HostError, match=reason):
        modelfile.read_model(_edited(tmp_path, edit))


@pytest.mark.parametrize("content, reason", [
    (b"", "empty"),
    (b'{"format": "ebike-tune-model", "version": 1, "num": [1', "not valid JSON"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "binary"),
])
def test_bad_files_are_refused(tmp_path, content, reason):
    path = tmp_path / "model.json"
    path.write_bytes(content)
    with pytest.raises(HostError, match=reason):
        modelfile.read_model(path)


def test_nan_is_refused(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(modelfile.to_dict(_model())).replace("0.5215", "NaN"))
    with pytest.raises(HostError, match="NaN is not a finite number"):
        modelfile.read_model(path)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(HostError, match="cannot read model"):
        modelfile.read_model(tmp_path / "nope.json")


# ---------------------------------------------------------------- the command


def _write_run(path, t_s, duty, rpm, lost=None):
    lost = np.zeros(len(t_s), int) if lost is None else lost
    with RunLogWriter(path, {"firmware_version": "test", "rate_hz": 200}) as w:
        for i in range(len(t_s)):
            w.write_row([t_s[i], i, 0.0, rpm[i], duty[i], 0, int(lost[i])])
    return path


@pytest.fixture(scope="module")
def run_csv(tmp_path_factory):
    return _write_run(tmp_path_factory.mktemp("run") / "run.csv", *prbs_run(seed=2))


def test_identify_writes_the_model_and_prints_the_table(run_csv, tmp_path, capsys):
    out, plot = tmp_path / "model.json", tmp_path / "fit.png"
    assert main(["identify", str(run_csv), "-o", str(out), "--plot", str(plot)]) == 0
    table = capsys.readouterr().out
    for row in ("num", "den", "poles", "zeros", "DC gain", "fit estimation", "fit validation"):
        assert row in table
    model = modelfile.read_model(out)
    assert abs(model.dc_gain / (NUM[-1] / DEN[-1]) - 1) < 0.01
    assert model.fit_validation_percent > 98 and model.source["file"] == "run.csv"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_identify_json_prints_the_model(run_csv, tmp_path, capsys):
    out = tmp_path / "model.json"
    assert main(["identify", str(run_csv), "--poles", "2", "--zeros", "0", "-o", str(out),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["den"]) == 3 and len(doc["num"]) == 1
    assert doc == json.loads(out.read_text())


@pytest.mark.parametrize("args, message", [
    (["--auto", "--poles", "2"], "--auto chooses the order"),
    (["--poles", "2", "--zeros", "2"], "2 zeros need more than 2 poles"),
])
def test_identify_option_errors(run_csv, tmp_path, capsys, args, message):
    assert main(["identify", str(run_csv), "-o", str(tmp_path / "m.json"), *args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("host: ") and message in err and "Traceback" not in err


def test_identify_refuses_a_constant_input_without_a_traceback(tmp_path, capsys):
    t_s = np.arange(2000) / 200
    run = _write_run(tmp_path / "flat.csv", t_s, np.full(2000, 0.3), np.linspace(0, 1, 2000))
    out = tmp_path / "model.json"
    assert main(["identify", str(run), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("host: ") and "no excitation" in err and "Traceback" not in err
    assert not out.exists()


def test_identify_reports_a_malformed_log(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"\x00\x01junk")
    assert main(["identify", str(bad), "-o", str(tmp_path / "m.json")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("host: ") and "Traceback" not in err
