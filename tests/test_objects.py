import pytest

from sixd_infer.errors import SixdError
from sixd_infer.objects import LMO_OBJECTS, obj_name, resolve_obj, resolve_objs


def test_table_is_lmo():
    assert LMO_OBJECTS == {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox",
                           11: "glue", 12: "holepuncher"}


@pytest.mark.parametrize("spec", ["duck", "DUCK", " Duck ", "9", 9, "09", "obj_000009",
                                  "OBJ_000009", "obj9"])
def test_resolve_duck_spellings(spec):
    assert resolve_obj(spec) == 9


def test_every_name_and_id_round_trips():
    for obj_id, name in LMO_OBJECTS.items():
        assert resolve_obj(name) == obj_id
        assert resolve_obj(f"obj_{obj_id:06d}") == obj_id
        assert obj_name(obj_id) == name


@pytest.mark.parametrize("spec", ["goose", "13", 2, "obj_000002", "", "obj_", True])
def test_unknown_lists_known_names(spec):
    with pytest.raises(SixdError) as e:
        resolve_obj(spec)
    msg = str(e.value)
    assert "unknown object" in msg and "duck (9)" in msg and "holepuncher (12)" in msg
    assert "\n" not in msg


def test_known_ids_of_another_dataset():
    assert resolve_obj("21", known_ids=range(1, 22)) == 21
    assert resolve_obj("obj_000021", known_ids=[21]) == 21
    with pytest.raises(SixdError):
        resolve_obj("21")  # not an LM-O object
    assert obj_name(21) == "obj_000021"


def test_resolve_objs():
    assert resolve_objs("duck, 5,obj_000010,duck") == [9, 5, 10]
    assert resolve_objs(["glue", 1]) == [11, 1]
    assert resolve_objs(None) is None and resolve_objs("") is None and resolve_objs([]) is None
    assert resolve_objs(12) == [12]
    with pytest.raises(SixdError, match="goose"):
        resolve_objs("duck,goose")
