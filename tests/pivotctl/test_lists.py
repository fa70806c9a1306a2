"""Every comma-separated option keeps one rule: no empty item beside others, and no item given twice."""

import pytest

from pivotctl.errors import InputError
from pivotctl.lists import comma_items, refuse_repeats


def test_items_are_stripped_and_an_empty_one_beside_others_is_a_slip():
    assert comma_items(" mujoco , pybullet", "--backend") == ["mujoco", "pybullet"]
    for slip in ("1,,2", "mujoco,", ",3"):
        with pytest.raises(InputError, match=f"--parts '{slip}' has an empty item; separate the items by single"):
            comma_items(slip, "--parts")
    assert comma_items(",", "--parts") == ["", ""]  # no item at all: the option's own check says what it takes


def test_the_first_item_given_twice_is_named_as_the_option_writes_it():
    refuse_repeats(["1", "2"], "1,2", "--parts")
    with pytest.raises(InputError, match="--parts '1,2,1,2' names '1' twice"):
        refuse_repeats(["1", "2", "1", "2"], "1,2,1,2", "--parts")
    with pytest.raises(InputError, match="--targets '10,10.0' names 10 twice"):
        refuse_repeats([10.0, 10.0], "10,10.0", "--targets", show="{:g}".format)


def test_a_long_list_is_cut_short_in_the_message():
    text = ",".join(["a"] * 500) + ","
    with pytest.raises(InputError) as refused:
        comma_items(text, "--parts")
    assert len(str(refused.value)) < 200
