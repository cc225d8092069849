"""Object names and BOP ids (LM-O table), and parsing of user object specs.

A user may name an object as ``duck``, ``9`` or ``obj_000009`` (case-insensitive); all three give 9.
"""
from __future__ import annotations

import re
from typing import Iterable

import numpy as np

from .errors import SixdError

#: LM-O (Brachmann et al. 2014, BOP version) object ids -> names.
LMO_OBJECTS: dict[int, str] = {
    1: "ape",
    5: "can",
    6: "cat",
    8: "driller",
    9: "duck",
    10: "eggbox",
    11: "glue",
    12: "holepuncher",
}
#: The LM-O / LINEMOD camera (Brachmann et al. 2014; BOP lmo camera.json), 640 x 480 px.
LMO_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
_NAME_TO_ID = {name: obj_id for obj_id, name in LMO_OBJECTS.items()}
_OBJ_RE = re.compile(r"^(?:obj_?)?0*(\d+)$", re.IGNORECASE)


def _known_list(known_ids: Iterable[int]) -> str:
    return ", ".join(
        f"{LMO_OBJECTS[i]} ({i})" if i in LMO_OBJECTS else str(i) for i in sorted(known_ids)
    )


def resolve_obj(s: str | int, known_ids: Iterable[int] | None = None) -> int:
    """BOP object id of ``s``: a name (``duck``), an id (``9``, ``"9"``) or ``obj_000009``.

    ``known_ids``: the ids that are valid (default: the LM-O ids). Names come from the LM-O table.
    Raises SixdError listing the known objects when ``s`` is none of them.
    """
    known = set(LMO_OBJECTS) if known_ids is None else {int(i) for i in known_ids}
    obj_id: int | None = None
    if isinstance(s, bool):  # bool is an int subclass; never an object id
        obj_id = None
    elif isinstance(s, int):
        obj_id = s
    else:
        text = str(s).strip().lower()
        if text in _NAME_TO_ID:
            obj_id = _NAME_TO_ID[text]
        else:
            m = _OBJ_RE.match(text)
            if m:
                obj_id = int(m.group(1))
    if obj_id is None or obj_id not in known:
        raise SixdError(
            f"unknown object {s!r}; known objects: {_known_list(known)} "
            "(give a name, an id or obj_XXXXXX)"
        )
    return obj_id


def resolve_objs(spec: str | int | Iterable[str | int] | None,
                 known_ids: Iterable[int] | None = None) -> list[int] | None:
    """Ids of a comma-separated spec (``"duck,5,obj_000010"``) or an iterable of specs.

    None or an empty spec gives None (meaning: all objects). Duplicates are dropped, order kept.
    """
    if spec is None:
        return None
    if isinstance(spec, (str, int)):
        items = [p for p in str(spec).split(",") if p.strip()]
    else:
        items = list(spec)
    if not items:
        return None
    known = None if known_ids is None else list(known_ids)
    out: list[int] = []
    for item in items:
        obj_id = resolve_obj(item, known)
        if obj_id not in out:
            out.append(obj_id)
    return out


def obj_name(obj_id: int) -> str:
    """Name of a BOP object id: the LM-O name, else ``obj_XXXXXX``."""
    return LMO_OBJECTS.get(int(obj_id), f"obj_{int(obj_id):06d}")
