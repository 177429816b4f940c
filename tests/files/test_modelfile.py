"""model.json's plausibility checks, its version-1 compatibility, dead time and fit gate."""

import json
import re

import pytest

from host.cli import main
from host.errors import HostError
from host.files import modelfile
from host.identify import PAPER_DEN as DEN
from host.identify import PAPER_NUM as NUM


def _model(**over):
    fields = dict(num=tuple(NUM), den=tuple(DEN), sample_rate_hz=200.0, operating_point_duty=0.5,
                  operating_point_rpm=0.91, fit_estimation_percent=99.0,
                  fit_validation_percent=98.9, source={"file": "run.csv"})
    fields.update(over)
    return modelfile.Model(**fields)


def _write(tmp_path, doc):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))
    return path


def test_dead_time_and_gate_round_trip(tmp_path):
    model = _model(dead_time_s=0.02, gate_failures=(("fit", "validation fit 0.72 % < 90 %"),))
    path = tmp_path / "model.json"
    modelfile.write_model(path, model)
    doc = json.loads(path.read_text())
    assert doc["version"] == 2 and doc["dead_time_s"] == 0.02
    assert doc["gate"] == {"passed": False, "failures": [
        {"check": "fit", "reason": "validation fit 0.72 % < 90 %"}]}
    assert modelfile.read_model(path) == model


def test_a_version_1_file_reads_with_no_dead_time_and_no_gate(tmp_path):
    doc = modelfile.to_dict(_model())
    doc["version"] = 1
    del doc["dead_time_s"], doc["gate"]
    model = modelfile.read_model(_write(tmp_path, doc))
    assert model.dead_time_s == 0.0 and not model.gate_checked and model.gate_failures == ()


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(sample_rate_hz=1e308), "sample_rate_hz 1e+308 Hz is outside"),
    (lambda d: d.update(sample_rate_hz=-200), "sample_rate_hz -200 Hz is outside"),
    (lambda d: d["operating_point"].update(duty=7), "operating_point.duty 7 is outside 0..1"),
    (lambda d: d["operating_point"].update(duty=-0.5), "operating_point.duty -0.5 is outside"),
    (lambda d: d["operating_point"].update(rpm=1e200), "operating_point.rpm 1e+200 rpm"),
    (lambda d: d.update(num=[1e300, 1.0]), "num[0] 1e+300 is outside"),
    (lambda d: d.update(num=[1.0], den=[1.0, 1e25, 1.0]), "poles: a root beyond"),
    (lambda d: d.update(num=[1e-20, 1.0], den=[1.0, 1.0, 1.0]), "zeros: a root beyond"),
    (lambda d: d.update(num=["8.86", 0.95]), "num[0] is '8.86', not a finite number"),
    (lambda d: d.update(dead_time_s=-0.01), "dead_time_s -0.01 s is outside 0..10 s"),
    (lambda d: d.update(dead_time_s=1e9), "dead_time_s 1e+09 s is outside"),
    (lambda d: d.pop("dead_time_s"), "dead_time_s is None"),
    (lambda d: d["fit_percent"].update(validation=250.0), "fit_percent.validation 250"),
    (lambda d: d["gate"].update(passed=False), "gate.passed is False with 0 failures"),
    (lambda d: d["gate"].update(failures=[{"check": 1}]), "gate.failures is not a list"),
    (lambda d: d["uncertainty"].update(den_std=[0, 1e400]), "uncertainty.den_std[1]"),
])
def test_absurd_values_are_refused_naming_the_field(tmp_path, edit, field):
    doc = modelfile.to_dict(_model(num_std=(0.002, 0.03), den_std=(0.0, 0.003, 0.003, 0.015),
                                   dc_gain_std=0.003))
    edit(doc)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc).replace("Infinity", "1e400"))
    with pytest.raises(HostError, match=re.escape(field)):
        modelfile.read_model(path)


def test_host_tune_refuses_an_absurd_model_in_one_line(tmp_path, capsys):
    doc = modelfile.to_dict(_model())
    doc["sample_rate_hz"] = 1e308
    path = _write(tmp_path, doc)
    assert main(["tune", str(path), "-o", str(tmp_path / "gains.json")]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"host: {path}: sample_rate_hz") and err.count("\n") == 1


def test_an_absurd_model_is_not_written(tmp_path):
    path = tmp_path / "model.json"
    with pytest.raises(HostError, match="not written: operating_point.duty 7"):
        modelfile.write_model(path, _model(operating_point_duty=7.0))
    assert not path.exists()
