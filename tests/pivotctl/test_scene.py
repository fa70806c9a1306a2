"""The scene description: defaults from the paper, TOML overrides, and clear errors."""

import dataclasses
import typing

import pytest

from pivotctl.scene import PAPER_PARTS, Scene, SceneError, load_scene, scene_from_dict, scene_to_dict, validate
from pivotctl.tables import _bounds


def write(tmp_path, text):
    path = tmp_path / "cell.toml"
    path.write_text(text)
    return path


def test_defaults_carry_the_paper_values():
    scene = load_scene()
    assert scene.arm.joint_limit_deg == 40 and scene.arm.kp == 30 and scene.arm.torque_gear == 20
    assert scene.gripper.travel == pytest.approx(0.0025)
    assert scene.contact.sliding == 0.85 and scene.contact.torsional == 0.004
    assert scene.sim.gravity == -9.81
    assert (PAPER_PARTS["1"].length, PAPER_PARTS["1"].width, PAPER_PARTS["1"].mass) == (0.215, 0.120, 0.82)
    assert PAPER_PARTS["2"].mass == 0.38 and PAPER_PARTS["3"].mass == 1.27
    assert scene.task.max_steps == 4000 and scene.task.hold_steps == 120


def test_toml_overrides_only_the_named_values_and_adds_parts(tmp_path):
    scene = load_scene(write(tmp_path, """
[gripper]
kp = 50000
[sim]
control_dt = 0.02
[parts.4]
length = 0.15
width = 0.09
thickness = 0.004
mass = 0.45
[parts.2]
mass = 0.4
"""))
    assert scene.gripper.kp == 50000 and scene.gripper.travel == Scene().gripper.travel
    assert scene.sim.n_substeps == 10
    assert scene.part("4").mass == 0.45 and scene.part(4).grasp_from_top == 0.02
    assert scene.part("2").mass == 0.4 and scene.part("2").length == 0.120


@pytest.mark.parametrize(("text", "message"), [
    ("[gripper\nkp = 1", "malformed TOML"),
    ("[gripper]\nkpp = 1", "unknown key gripper.kpp"),
    ("[robot]\nx = 1", "unknown key robot in"),
    ("[gripper]\nkp = -5", "must be above 0 and at most 1e"),
    ("[gripper]\nkp = 'stiff'", "must be a finite number, got 'stiff'"),
    ("[arm]\njoint_limit_deg = 30", "within the joint limit"),
    ("[task]\ntarget_max_deg = 60", "within the joint limit"),
    ("[sim]\ncontrol_dt = 0.005", "whole multiple"),
    ("[sim]\nnoslip_iterations = 2.5", "whole number"),
    ("[parts.9]\nlength = 0.1", "parts.9"),
    ("[contact]\ntorsional = nan", "finite"),
    ("[task]\nmax_steps = nan", "whole number"),
    ("[task]\nmax_steps = inf", "whole number"),
    ("[gripper]\nkp = [1.0, 2.0]", "must be a finite number, got [1.0, 2.0]"),
    ("[arm]\nbox_size = 0.06", "list of 3 numbers"),
    ("[arm]\nbox_size = [0.06, 0.05]", "list of 3 numbers"),
    ("[sim]\ncontrol_dt = 0.0009", "whole multiple"),
])
def test_bad_toml_is_refused_with_a_message_naming_the_problem(tmp_path, text, message):
    with pytest.raises(SceneError, match=message.replace("[", r"\[").replace(".", r"\.")):
        load_scene(write(tmp_path, text))


def test_a_file_saved_with_a_byte_order_mark_reads_as_without_one(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes("\ufeff[gripper]\nkp = 50000\n".encode())
    assert load_scene(path).gripper.kp == 50000


def test_missing_file_and_unknown_part_are_scene_errors(tmp_path):
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="unknown part '7'"):
        Scene().part("7")


@pytest.mark.parametrize("name", ["a/../../x", "", "a b", "a\nb", "1,2", "[bold]x", "x" * 33])
def test_a_part_name_that_could_leave_its_folder_or_split_a_list_is_refused(name):
    part = {"length": 0.15, "width": 0.09, "thickness": 0.004, "mass": 0.45}
    with pytest.raises(SceneError, match="part name .* must be 1 to 32 letters, digits, _ or -"):
        scene_from_dict({"parts": {name: part}})
    assert scene_from_dict({"parts": {"my-part_4": part}}).part("my-part_4").mass == 0.45


def test_a_scene_round_trips_through_plain_tables(tmp_path):
    scene = load_scene(write(tmp_path, "[arm]\nbox_size = [0.05, 0.05, 0.05]\n[parts.4]\nlength = 0.15\nwidth = 0.09\n"
                                       "thickness = 0.004\nmass = 0.45\n"))
    assert scene_from_dict(scene_to_dict(scene)) == scene


def test_every_scene_number_declares_a_lower_and_an_upper_bound() -> None:
    """A field added to the scene without a range would take any value: every number, and every item of a
    tuple of numbers, must declare both bounds."""
    tables = [hint for hint in typing.get_type_hints(Scene).values() if dataclasses.is_dataclass(hint)]
    tables.append(typing.get_args(typing.get_type_hints(Scene)["parts"])[1])
    for table in tables:
        for name, hint in typing.get_type_hints(table, include_extras=True).items():
            items = typing.get_args(hint) if typing.get_origin(hint) is tuple else (hint,)
            for item in items:
                bounds = _bounds(item)
                assert {"ge", "gt"} & bounds.keys() and {"le", "lt"} & bounds.keys(), f"{table.__name__}.{name}"


def test_a_scene_built_in_code_is_checked_as_a_file_is():
    scene = dataclasses.replace(Scene(), arm=dataclasses.replace(Scene().arm, kp=-3.0))
    with pytest.raises(SceneError, match="arm.kp must be above 0"):
        validate(scene)
    assert validate(Scene()) == Scene()


def test_a_whole_number_is_taken_for_a_float_but_no_text_or_boolean_is_taken_for_a_number(tmp_path):
    assert load_scene(write(tmp_path, "[arm]\nkp = 25\n")).arm.kp == 25.0
    for text in ('[arm]\nkp = "25"\n', "[arm]\nkp = true\n", "[arm]\nkp = 1979-05-27\n", "[task]\nmax_steps = 600.0\n"):
        with pytest.raises(SceneError, match="must be a"):
            load_scene(write(tmp_path, text))
