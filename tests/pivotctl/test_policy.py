"""Loading a trained policy as data (never running code from the file) and holding it to the contract it was trained on."""

import base64
import dataclasses
import hashlib
import json
import pickle
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pivotctl import caps
from pivotctl.policy import ContractError, PolicyError, check_contract, check_onnx, contract_differences, load_policy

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
    long = contract_differences({"observation": "x" * 100_000, **{f"k{i}": i for i in range(20)}}, {"observation": "full"})
    assert len(long) == 9 and long[-1] == "and 13 more" and max(map(len, long)) < 100  # a file's values, cut short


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
@pytest.mark.slow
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


# --- the data member of a zip, and an exported model checked as data before onnxruntime sees it ---------------
def test_a_data_member_past_its_cap_is_refused_unparsed(tmp_path):
    folder = tmp_path / "lists"
    shutil.copytree(EXAMPLE, folder, ignore=shutil.ignore_patterns("export*"))
    lists = b"[" + b"[]," * (caps.POLICY_DATA_BYTES_MAX // 3) + b"[]]"  # parsed, some 25 times its size
    _rewrite(folder / "policy.zip", replace={"data": lists})
    with pytest.raises(PolicyError, match="data unpacks to more than 1 MiB"):
        load_policy(folder)


def _model(nodes, initializers=(), sparse=(), inputs=None, outputs=None, functions=()):
    """An ONNX model taking ``observation`` [N, 8] to ``action`` [N, 2] (unless other signatures are given)."""
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        nodes, "policy", [inputs or helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["N", 8])],
        [outputs or helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", 2])], initializer=list(initializers),
        sparse_initializer=list(sparse))
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], functions=list(functions))


def _external(tensor):
    """``tensor`` as if saved beside its model (its data in ``weights.bin``)."""
    from onnx import TensorProto, external_data_helper

    external_data_helper.set_external_data(tensor, location="weights.bin")
    tensor.data_location = TensorProto.EXTERNAL
    tensor.ClearField("raw_data")
    return tensor


def _weights(name="weights"):
    from onnx import numpy_helper

    return numpy_helper.from_array(np.zeros((8, 2), np.float32), name)


def _linear():
    from onnx import helper

    return helper.make_node("MatMul", ["observation", "weights"], ["action"])


def _external_models():
    """Models with one tensor's data outside them, in each place a tensor can be."""
    from onnx import TensorProto, helper

    sparse = helper.make_sparse_tensor(_external(_weights("values")), helper.make_tensor("i", TensorProto.INT64, [1], [0]),
                                       [16])
    constant = helper.make_node("Constant", [], ["weights"], value=_external(_weights()))
    branch = helper.make_graph([helper.make_node("Constant", [], ["w"], value=_external(_weights("w")))], "branch", [],
                               [helper.make_tensor_value_info("w", TensorProto.FLOAT, [8, 2])])
    condition = helper.make_tensor("yes", TensorProto.BOOL, [], [True])
    choose = [helper.make_node("Constant", [], ["yes"], value=condition),
              helper.make_node("If", ["yes"], ["weights"], then_branch=branch, else_branch=branch), _linear()]
    return {"an initializer": _model([_linear()], [_external(_weights())]),
            "a sparse initializer": _model([_linear()], [_weights()], sparse=[sparse]),
            "a Constant node": _model([constant, _linear()]),
            "a Constant in an If's branch": _model(choose)}


@pytest.mark.parametrize("where", ["an initializer", "a sparse initializer", "a Constant node",
                                   "a Constant in an If's branch"])
def test_a_tensor_with_external_data_is_refused_wherever_it_is(tmp_path, where):
    model = _external_models()[where]
    with pytest.raises(PolicyError, match="keeps its data in an external file .'weights.bin'.; external data is never read"):
        check_onnx(model.SerializeToString(), tmp_path / "policy.onnx")


def test_nodes_are_counted_in_subgraphs_too(tmp_path):
    from onnx import TensorProto, helper

    def branching(nodes_per_branch: int) -> bytes:
        body = helper.make_graph([helper.make_node("Identity", ["observation"], ["o"])] * nodes_per_branch, "branch", [],
                                 [helper.make_tensor_value_info("o", TensorProto.FLOAT, ["N", 8])])
        yes = helper.make_tensor("yes", TensorProto.BOOL, [], [True])
        nodes = [helper.make_node("Constant", [], ["yes"], value=yes),
                 helper.make_node("If", ["yes"], ["x"], then_branch=body, else_branch=body), _linear()]
        return _model(nodes, [_weights()]).SerializeToString()

    with pytest.raises(PolicyError, match="more than 10,000 nodes"):
        check_onnx(branching(caps.ONNX_NODES_MAX // 2), tmp_path / "policy.onnx")  # 3 in the graph, the rest in its If
    check_onnx(branching(caps.ONNX_NODES_MAX // 2 - 2), tmp_path / "policy.onnx")


def test_a_tensor_of_a_known_size_past_the_cap_is_refused_declared_or_inferred(tmp_path):
    from onnx import TensorProto, helper, numpy_helper

    declared = _model([_linear()], [_weights()])
    declared.graph.value_info.append(helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 2**12, 2**13]))
    shape = numpy_helper.from_array(np.array([2**12, 2**13], np.int64), "shape")
    inferred = _model([helper.make_node("ConstantOfShape", ["shape"], ["big"]), _linear()], [_weights(), shape])
    for model in (declared, inferred):
        with pytest.raises(PolicyError, match="has 3.36e.07 elements, more than the 16,777,216"):
            check_onnx(model.SerializeToString(), tmp_path / "policy.onnx")
    shape.CopyFrom(numpy_helper.from_array(np.array([2**12, 2**12], np.int64), "shape"))  # at the cap: fine
    check_onnx(_model([helper.make_node("ConstantOfShape", ["shape"], ["big"]), _linear()], [_weights(), shape])
               .SerializeToString(), tmp_path / "policy.onnx")


def exported_copy(tmp_path, model):
    """The example's exported folder with ``model`` as its policy.onnx, the digest updated to match."""
    folder = tmp_path / "export"
    shutil.copytree(EXAMPLE / "export", folder, dirs_exist_ok=True)
    data = model.SerializeToString()
    record = json.loads((folder / "policy.json").read_text())
    record["onnx"]["sha256"] = hashlib.sha256(data).hexdigest()
    (folder / "policy.onnx").write_bytes(data)
    (folder / "policy.json").write_text(json.dumps(record))
    return folder


def _signatures():
    from onnx import TensorProto, helper

    def info(name, kind=TensorProto.FLOAT, shape=("N", 8)):
        return helper.make_tensor_value_info(name, kind, list(shape))

    cast = helper.make_node("Cast", ["observation"], ["x"], to=TensorProto.FLOAT)
    return {
        "a double input": ([cast, helper.make_node("MatMul", ["x", "weights"], ["action"])],
                           info("observation", TensorProto.DOUBLE), None),
        "another input name": ([helper.make_node("MatMul", ["obs", "weights"], ["action"])], info("obs"), None),
        "a fixed batch": ([_linear()], info("observation", shape=(1, 8)), None),
        "9 observations": ([helper.make_node("Slice", ["observation", "start", "end", "axis"], ["x"]),
                            helper.make_node("MatMul", ["x", "weights"], ["action"])], info("observation", shape=("N", 9)),
                           None),
        "a string output": ([helper.make_node("MatMul", ["observation", "weights"], ["a"]),
                             helper.make_node("Cast", ["a"], ["action"], to=TensorProto.STRING)], None,
                            info("action", TensorProto.STRING, ("N", 2))),
    }


@pytest.mark.parametrize("signature", ["a double input", "another input name", "a fixed batch", "9 observations",
                                       "a string output"])
def test_an_exported_model_of_another_signature_is_refused_where_it_is_loaded(tmp_path, signature):
    from onnx import numpy_helper

    nodes, inputs, outputs = _signatures()[signature]
    slicing = [numpy_helper.from_array(np.array([v], np.int64), n) for n, v in (("start", 0), ("end", 8), ("axis", 1))]
    folder = exported_copy(tmp_path, _model(nodes, [_weights(), *slicing], inputs=inputs, outputs=outputs))
    with pytest.raises(PolicyError, match=r"does not map a batch of observations to actions as a policy must \(input "
                                          r"'observation' float32 \[N, 8\], output 'action' float32 \[N, 2\]\)"):
        load_policy(folder)


def test_a_crafted_model_of_the_right_signature_loads_and_acts(tmp_path):
    policy = load_policy(exported_copy(tmp_path, _model([_linear()], [_weights()])))
    assert np.array_equal(policy.act_batch(np.ones((3, 8), np.float32)), np.zeros((3, 2), np.float32))


def _asking_for_16_gb():
    """A model that sizes a tensor from the observation (at least 4 G floats, 16 GB): only a run knows its size."""
    from onnx import TensorProto, helper, numpy_helper

    def constant(name, value, kind=np.float32):
        return numpy_helper.from_array(np.array(value, kind), name)

    nodes = [helper.make_node("Abs", ["observation"], ["abs"]), helper.make_node("ReduceMax", ["abs"], ["m"], keepdims=0),
             helper.make_node("Add", ["m", "one"], ["m1"]), helper.make_node("Mul", ["m1", "4e9"], ["n"]),
             helper.make_node("Cast", ["n"], ["count"], to=TensorProto.INT64),
             helper.make_node("Unsqueeze", ["count", "axis"], ["shape"]),
             helper.make_node("ConstantOfShape", ["shape"], ["ones"]),
             helper.make_node("ReduceSum", ["ones"], ["sum"], keepdims=0),
             helper.make_node("MatMul", ["observation", "weights"], ["a"]), helper.make_node("Mul", ["a", "sum"], ["action"])]
    return _model(nodes, [_weights(), constant("one", 1.0), constant("4e9", 4e9), constant("axis", [0], np.int64)])


def test_an_allocation_past_onnxruntimes_cap_fails_the_call_not_the_machine(tmp_path):
    policy = load_policy(exported_copy(tmp_path, _asking_for_16_gb()))
    with pytest.raises(PolicyError, match="failed to act: .*ConstantOfShape.*Available memory of .* is smaller "
                                          "than requested bytes of 16000000000") as refused:
        policy.act_batch(np.zeros((1, 8), np.float32))
    available = int(re.search(r"Available memory of (\d+)", str(refused.value)).group(1))
    assert available <= caps.ONNX_MEMORY_BYTES_MAX  # what the arena has left of its cap, shared by every session


@pytest.mark.parametrize("command", [["eval", "{policy}", "--targets", "0", "--runs", "1"],
                                     ["rollout", "{policy}", "--controller", "policy"]])
@pytest.mark.slow
def test_a_policy_that_fails_as_it_acts_is_one_line_on_stderr_without_onnxruntimes_log_or_a_progress_bar(
        tmp_path, command):
    """In a process of its own, so that what onnxruntime writes to file descriptor 2 itself is seen too."""
    folder = exported_copy(tmp_path, _asking_for_16_gb())
    result = subprocess.run([sys.executable, "-m", "pivotctl", *(w.format(policy=folder) for w in command)],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [result.stderr.strip()], result.stderr
    assert result.stderr.startswith(f"pivotctl: error: the policy {folder / 'policy.onnx'} failed to act: ")
