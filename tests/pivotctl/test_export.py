"""pivotctl export: an ONNX policy folder that acts as the stable-baselines3 policy does, runs in eval,
rollout and deploy, and deploys without torch or stable-baselines3."""

import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pivotctl.cli import app
from pivotctl.export import TOLERANCE, check_observations, not_an_export
from pivotctl.policy import PolicyError, load_policy, read_policy
from pivotctl.rules import success_band

runner = CliRunner()
EXAMPLES = Path(__file__).parents[2] / "examples"
POLICIES = ("policy-deploy", "policy-position-part1")


@pytest.fixture(scope="module", params=POLICIES)
def exported(request, tmp_path_factory):
    """Each example policy exported afresh by the CLI, with its original."""
    out = tmp_path_factory.mktemp("export") / request.param
    result = runner.invoke(app, ["export", str(EXAMPLES / request.param), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    return load_policy(EXAMPLES / request.param), load_policy(out), json.loads(result.stdout)


@pytest.mark.slow
def test_the_exported_policy_acts_as_stable_baselines3_within_the_tolerance(exported):
    original, onnx, report = exported
    obs = check_observations(original.observation_size, count=10_000, seed=7)
    assert onnx.form == "onnx" and original.form == "sb3"
    assert np.abs(onnx.act_batch(obs) - original.act_batch(obs)).max() <= TOLERANCE
    assert report["check"]["observations"] == 10_000 and report["check"]["max_abs_difference"] <= TOLERANCE


def test_exported_actions_are_clipped_as_the_env_clips_them(exported):
    original, onnx, _ = exported
    obs = check_observations(original.observation_size, count=2000, seed=3) * 10  # far outside: means leave [-1, 1]
    actions = onnx.act_batch(np.clip(obs, -10, 10))
    assert actions.min() >= -1.0 and actions.max() <= 1.0
    assert np.array_equal(onnx.act(obs[0].clip(-10, 10)), actions[0])


def test_the_contract_travels_with_the_export(exported):
    original, onnx, _ = exported
    record = json.loads((onnx.path.parent / "policy.json").read_text())
    assert record["contract"] == original.run["contract"] and onnx.spec == original.spec
    assert len(record["observation_layout"]) == record["contract"]["observation_size"]
    assert record["source"]["sha256"] == hashlib.sha256(original.path.read_bytes()).hexdigest()
    assert record["smoothing"] == original.spec.smoothing
    assert (onnx.path.parent / "NOTE.md").read_text().startswith("# Exported pivotctl policy")


@pytest.mark.parametrize("name", POLICIES)
def test_the_shipped_exports_are_of_the_shipped_policies(name):
    original, onnx = load_policy(EXAMPLES / name), load_policy(EXAMPLES / name / "export")
    record = json.loads((EXAMPLES / name / "export" / "policy.json").read_text())
    assert record["source"]["sha256"] == hashlib.sha256(original.path.read_bytes()).hexdigest()
    obs = check_observations(original.observation_size, count=10_000, seed=11)
    assert np.abs(onnx.act_batch(obs) - original.act_batch(obs)).max() <= TOLERANCE


@pytest.mark.slow
def test_eval_of_the_export_gives_the_zips_results_cell_by_cell():
    """Success and drops agree in every cell. The exported actions' float rounding (a few 1e-6) carries
    through the episode into final errors up to 1e-2 deg apart in MuJoCo, a thirtieth of the narrowest
    success zone (0.3 deg); PyBullet's contacts amplify it into errors up to a few tenths of a degree
    apart, inside the success zone."""
    name = EXAMPLES / "policy-deploy"
    reports = []
    for policy in (name, name / "export"):
        result = runner.invoke(app, ["eval", str(policy), "--parts", "1,2", "--targets", "-30,5,25", "--runs", "2",
                                     "--backend", "all", "--json"])
        assert result.exit_code == 0, result.output
        reports.append(json.loads(result.stdout)["cells"])
    zipped, onnx = reports
    assert len(zipped) == len(onnx) == 12
    for a, b in zip(zipped, onnx, strict=True):
        assert (a["backend"], a["part"], a["target"]) == (b["backend"], b["part"], b["target"])
        assert (a["success_rate"], a["drop_rate"]) == (b["success_rate"], b["drop_rate"])
        tolerance = 1e-2 if a["backend"] == "mujoco" else success_band(a["target"])
        assert a["error_mean"] == pytest.approx(b["error_mean"], abs=tolerance)


BLOCKED = """
import sys

class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "stable_baselines3"):
            raise ImportError(f"{name} is blocked in this test")

sys.meta_path.insert(0, Blocked())
sys.argv = ["pivotctl", *sys.argv[1:]]
from pivotctl.cli import main
main()
"""


@pytest.mark.slow
def test_deploying_an_export_imports_neither_torch_nor_stable_baselines3():
    result = subprocess.run([sys.executable, "-c", BLOCKED, "deploy", str(EXAMPLES / "policy-deploy" / "export"),
                             "--target", "20", "--json"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["outcome"] == "success"


def test_the_block_is_real_a_zip_policy_needs_torch():
    result = subprocess.run([sys.executable, "-c", BLOCKED, "deploy", str(EXAMPLES / "policy-deploy"),
                             "--target", "20", "--json"], capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "is blocked in this test" in result.stderr


def test_an_export_is_not_written_over_unless_forced(tmp_path):
    out = tmp_path / "exp"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = runner.invoke(app, ["export", str(EXAMPLES / "policy-position-part1"), "--out", str(out)])
    assert result.exit_code == 2 and "already exists" in result.stderr
    assert (out / "keep.txt").read_text() == "mine"
    result = runner.invoke(app, ["export", str(EXAMPLES / "policy-position-part1"), "--out", str(out), "--force"])
    assert result.exit_code == 2 and "--force replaces only an exported folder" in result.stderr  # keep.txt is not one
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    (out / "keep.txt").unlink()
    shutil.copytree(EXAMPLES / "policy-position-part1" / "export", out, dirs_exist_ok=True)
    result = runner.invoke(app, ["export", str(EXAMPLES / "policy-position-part1"), "--out", str(out), "--force"])
    assert result.exit_code == 0 and sorted(p.name for p in out.iterdir()) == ["NOTE.md", "policy.json", "policy.onnx"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left, nor the old one


def test_an_export_refuses_an_export(tmp_path):
    result = runner.invoke(app, ["export", str(EXAMPLES / "policy-position-part1" / "export"), "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "already an exported policy" in result.stderr


@pytest.fixture
def copy(tmp_path):
    folder = tmp_path / "export"
    shutil.copytree(EXAMPLES / "policy-position-part1" / "export", folder)
    return folder


def test_a_model_that_does_not_match_its_digest_is_refused(copy):
    model = copy / "policy.onnx"
    model.write_bytes(model.read_bytes()[:-1] + b"\x00")
    with pytest.raises(PolicyError, match="does not match the digest"):
        load_policy(copy)


def test_a_contract_without_the_models_digest_is_refused(copy):
    record = json.loads((copy / "policy.json").read_text())
    del record["onnx"]["sha256"]
    (copy / "policy.json").write_text(json.dumps(record))
    with pytest.raises(PolicyError, match="gives no onnx.sha256, the digest of policy.onnx"):
        load_policy(copy)


def test_a_contract_that_is_not_one_is_refused(copy):
    (copy / "policy.json").write_text('{"format": "something else"}')
    with pytest.raises(PolicyError, match="not a pivotctl policy contract"):
        load_policy(copy)
    (copy / "policy.json").write_text("{")
    with pytest.raises(PolicyError, match="not a readable exported policy"):
        load_policy(copy)


@pytest.mark.parametrize(("key", "change", "message"), [
    ("observation_layout", lambda r: r["observation_layout"].reverse(), "observation_layout does not describe"),
    ("action_layout", lambda r: r["action_layout"][0].update(scale=1.0), "action_layout does not describe"),
    ("smoothing", lambda r: r.update(smoothing={"kind": "ruckig"}), "smoothing does not describe"),
    ("onnx.file", lambda r: r["onnx"].update(file="../other.onnx"), "onnx.file must be 'policy.onnx'"),
    ("onnx.input", lambda r: r["onnx"].update(input="obs"), "onnx.input must be 'observation'"),
])
def test_a_contract_whose_description_is_not_its_env_is_refused(copy, key, change, message):
    """What policy.json tells a program outside pivotctl must be what pivotctl itself feeds the model."""
    record = json.loads((copy / "policy.json").read_text())
    change(record)
    (copy / "policy.json").write_text(json.dumps(record))
    with pytest.raises(PolicyError, match=re.escape(message)):
        read_policy(copy)


def test_a_model_that_is_not_onnx_is_refused(copy):
    record = json.loads((copy / "policy.json").read_text())
    (copy / "policy.onnx").write_bytes(b"not a model")
    record["onnx"]["sha256"] = hashlib.sha256(b"not a model").hexdigest()
    (copy / "policy.json").write_text(json.dumps(record))
    with pytest.raises(PolicyError, match="not a model onnxruntime can run"):
        load_policy(copy)


def test_only_a_folder_that_is_exactly_an_export_is_one_force_may_replace(copy, tmp_path):
    assert not_an_export(copy) is None
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not_an_export(empty) is None  # nothing in it to lose
    (copy / "extra.txt").write_text("mine")
    assert not_an_export(copy) == "holds files export does not write (extra.txt)"
    (copy / "extra.txt").unlink()
    (copy / "NOTE.md").unlink()
    assert not_an_export(copy) == "lacks NOTE.md of the files an export holds: it is not an export"
    (copy / "NOTE.md").symlink_to(copy / "policy.json")
    assert not_an_export(copy) == "holds files export does not write (NOTE.md)"  # a link is not an export's file
    (copy / "NOTE.md").unlink()
    (copy / "NOTE.md").write_text("a note")
    (copy / "policy.json").write_text('{"format": "my-tool/1"}')
    assert "is not an export's contract (no format 'pivotctl-policy/1')" in not_an_export(copy)
    (copy / "policy.json").write_text("[" * 100_000)
    assert "is not an export's contract" in not_an_export(copy)
    (copy / "policy.json").write_bytes(b" " * (4 * 2**20 + 1))  # past the contract's cap: not parsed
    assert "is larger than 4 MiB" in not_an_export(copy)
    (copy / "policy.json").unlink()
    (copy / "policy.json").symlink_to("/dev/zero")
    assert not_an_export(copy) == "holds files export does not write (policy.json)"
    link = tmp_path / "link"
    link.symlink_to(copy)
    assert not_an_export(link) == "is not a folder"
