"""Loading a trained policy as data (never running code from the file) and holding it to the contract it was trained on."""

import base64
import dataclasses
import json
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pivotctl.policy import ContractError, PolicyError, check_contract, contract_differences, load_policy

EXAMPLE = Path(__file__).parents[2] / "examples" / "policy-position-part1"


@pytest.fixture(scope="module")
def example():
    return load_policy(EXAMPLE)


def test_contracts_differ_in_the_entries_named():
    trained = {"observation": "full", "actuator": "position", "control_dt": 0.01}
    requested = {"observation": "full", "actuator": "torque", "control_dt": 0.02}
    assert contract_differences(trained, requested) == [
        "actuator: trained 'position', requested 'torque'", "control_dt: trained 0.01, requested 0.02"]
    assert contract_differences(trained, dict(trained)) == []


def test_the_policy_fits_its_own_env(example):
    assert check_contract(example, example.spec) == []


def test_another_actuator_is_refused_unless_told_to_go_on(example):
    torque = dataclasses.replace(example.spec, actuator="torque")
    with pytest.raises(ContractError, match="actuator: trained 'position', requested 'torque'.*--ignore-contract"):
        check_contract(example, torque)
    assert len(check_contract(example, torque, go_on=True)) >= 2  # the actuator and the action's meaning


def test_observations_the_network_cannot_take_are_refused_even_when_told_to_go_on(example):
    paper = dataclasses.replace(example.spec, observation="paper")
    with pytest.raises(ContractError, match="cannot be ignored"):
        check_contract(example, paper, go_on=True)


# --- loading runs no code from the file -------------------------------------------------------------

SERIALIZED = ("policy_class", "learning_rate", "lr_schedule", "clip_range", "observation_space", "action_space",
              "ep_info_buffer", "ep_success_buffer", "_last_obs", "rollout_buffer_class")
"""The cloudpickled fields of a stable-baselines3 PPO zip (``PPO.load`` unpickles each of them)."""


class _Payload:
    """Pickles to a call that creates ``marker``: whoever unpickles it runs code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"__import__('pathlib').Path({str(self.marker)!r}).touch() or 0",))


def poisoned_copy(source: Path, folder: Path, marker: Path, fields=SERIALIZED) -> Path:
    """A copy of the run folder ``source`` whose policy zip carries the payload in each of ``fields``
    (and in a field of its own), everything else as it was."""
    shutil.copytree(source, folder, ignore=shutil.ignore_patterns("export*"))
    payload = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    zip_path = folder / "policy.zip"
    with zipfile.ZipFile(source / "policy.zip") as original:
        members = {name: original.read(name) for name in original.namelist()}
    data = json.loads(members["data"])
    for key in (*fields, "added_by_the_sender"):
        data[key] = {":type:": "<class 'object'>", ":serialized:": payload}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(zip_path, "w") as poisoned:
        for name, content in members.items():
            poisoned.writestr(name, content)
    return folder


def test_the_poison_is_real_stable_baselines3_would_run_it(tmp_path):
    from stable_baselines3.common.save_util import json_to_data

    marker = tmp_path / "ran"
    folder = poisoned_copy(EXAMPLE, tmp_path / "poisoned", marker, fields=("ep_info_buffer",))
    with zipfile.ZipFile(folder / "policy.zip") as archive:
        json_to_data(archive.read("data").decode())  # what PPO.load does with the data member
    assert marker.exists()


def test_loading_a_poisoned_policy_runs_none_of_it_and_acts_as_the_original(tmp_path, example):
    marker = tmp_path / "ran"
    poisoned = load_policy(poisoned_copy(EXAMPLE, tmp_path / "poisoned", marker))
    obs = np.random.default_rng(0).uniform(-2, 2, (64, example.observation_size)).astype(np.float32)
    assert not marker.exists()
    assert np.array_equal(poisoned.act_batch(obs), example.act_batch(obs))


def test_the_rebuilt_network_acts_exactly_as_stable_baselines3_loads_it(example):
    from stable_baselines3 import PPO

    model = PPO.load(EXAMPLE / "policy.zip", device="cpu")  # our own file: safe to unpickle here
    obs = np.random.default_rng(1).uniform(-3, 3, (1000, example.observation_size)).astype(np.float32)
    assert np.array_equal(example.act_batch(obs), model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("command", [
    ["eval", "{policy}", "--targets", "-20,20", "--runs", "1", "--workers", "2", "--json"],
    ["deploy", "{policy}", "--target", "20", "--json"],
    ["rollout", "{policy}", "--target", "20", "--json"],
])
def test_commands_given_a_poisoned_policy_run_none_of_it(tmp_path, command):
    marker = tmp_path / "ran"
    folder = poisoned_copy(EXAMPLE, tmp_path / "poisoned", marker)
    result = subprocess.run([sys.executable, "-m", "pivotctl", *(w.format(policy=folder) for w in command)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode in (0, 1), result.stderr  # 1: deploy of a policy trained unsmoothed may not succeed
    assert json.loads(result.stdout) and not marker.exists()


@pytest.mark.parametrize(("damage", "message"), [
    (lambda z: z.write_bytes(b"not a zip"), "not a readable zip"),
    (lambda z: z.write_bytes(z.read_bytes()[:2000]), "not a readable zip"),
    (lambda z: _rewrite(z, drop="policy.pth"), "has no 'policy.pth'"),
    (lambda z: _rewrite(z, replace={"policy.pth": pickle.dumps(_Payload(z.parent / "ran"))}), "not a plain tensor file"),
    (lambda z: _rewrite(z, replace={"data": b"{not json"}), "data is not JSON"),
])
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_damaged_policy_zip_is_refused_in_one_line(tmp_path, damage, message):
    folder = tmp_path / "damaged"
    shutil.copytree(EXAMPLE, folder, ignore=shutil.ignore_patterns("export*"))
    damage(folder / "policy.zip")
    with pytest.raises(PolicyError, match=message):
        load_policy(folder)
    assert not (folder / "ran").exists()


def test_weights_that_do_not_fit_the_recorded_network_are_refused(tmp_path):
    folder = tmp_path / "other-arch"
    shutil.copytree(EXAMPLE, folder, ignore=shutil.ignore_patterns("export*"))
    run = json.loads((folder / "run.json").read_text())
    run["config"]["net_arch"] = [16, 16]
    (folder / "run.json").write_text(json.dumps(run))
    with pytest.raises(PolicyError, match="do not fit the network its run file describes"):
        load_policy(folder)


def _rewrite(zip_path: Path, drop: str | None = None, replace: dict[str, bytes] | None = None) -> None:
    with zipfile.ZipFile(zip_path) as archive:
        members = {name: archive.read(name) for name in archive.namelist() if name != drop}
    members |= replace or {}
    with zipfile.ZipFile(zip_path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
