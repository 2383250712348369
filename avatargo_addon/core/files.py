"""The project's files other than tracker logs (no bpy): JSON in and out, written atomically;
bone maps (``--bone-map`` and the panel's presets); calibrations (the panel's files, the one beside
every recorded take, the one inside a report), all in one shape through one writer.

Every writer goes through a temporary file beside the target and a rename, so a failure never leaves
a partial file and never touches an existing one.
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from typing import Any

from .calibration import Calibration
from .errors import AvatarGoError, CalibrationError, MappingError, OutputError
from .humanoid import ALL_ROLES, FINGER_ROLES

BONE_MAP_FORMAT = "avatargo-bone-map"
#: the rig files the tool imports (through Blender's importers)
RIG_EXTENSIONS = (".fbx", ".glb", ".gltf", ".vrm", ".bvh", ".blend")


def other_separator(header: Sequence[str]) -> str | None:
    """How a CSV header read as one column is separated instead of by commas, as a message names it
    (``"';'"``, ``"tabs"``): a spreadsheet's "CSV" in a locale whose list separator is not a comma.
    None when it is not."""
    sep = next((c for c in (";", "\t", "|") if len(header) == 1 and c in header[0]), None)
    return None if sep is None else {"\t": "tabs"}.get(sep, f"'{sep}'")


def make_folder(path: str) -> None:
    """Make the output folder ``path`` (``-o``) and its parents; one line when a file is there or
    it cannot be made."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"{path}: a file, not a folder (-o names the folder to write into)")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: cannot make the folder ({exc.strerror or exc})") from None


def check_rig_first(rig: str, logs: list[str], usage: str) -> None:
    """A one-line error when the command line names a log where its rig goes and a rig among
    its logs (``retarget LOG RIG``): the order, said with the command's ``usage``."""
    is_rig = [p.lower().endswith(RIG_EXTENSIONS) for p in (rig, *logs)]
    if not is_rig[0] and any(is_rig[1:]):
        raise AvatarGoError(f"{rig}: a log where the rig goes: the rig comes first, then the log ({usage})")


def tmp_beside(path: str, suffix: str) -> str:
    """A fresh temporary path in ``path``'s folder (hidden, ``suffix``), not yet created."""
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".avatargo-", suffix=suffix, dir=d)
    os.close(fd)
    os.unlink(tmp)
    return tmp


def write_text_atomic(path: str, text: str) -> None:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` through a temporary file and a rename."""
    tmp = tmp_beside(path, os.path.splitext(path)[1] + ".part")
    try:
        with open(tmp, "x", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json_atomic(path: str, data: Any) -> None:
    """``data`` as indented JSON, atomically (see :func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def read_json(path: str, what: str, error: type[AvatarGoError] = AvatarGoError) -> Any:
    """The JSON in ``path``; a file that cannot be read or parsed raises ``error`` in one line
    naming the file (and the line, for a syntax error). A byte-order mark (an editor's UTF-8) is
    read past."""
    try:
        with open(path, encoding="utf-8-sig") as fh:
            return json.load(fh)
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:  # a rig or another binary file given as the JSON
        raise error(f"{path}: not a {what} (JSON text): byte {exc.start + 1} is not UTF-8") from None
    except json.JSONDecodeError as exc:
        line = getattr(exc, "lineno", None)
        raise error(f"{path}{f':{line}' if line else ''}: not valid JSON: {getattr(exc, 'msg', exc)}") from None


def check_output(path: str, allowed: tuple[str, ...], refused: dict[str, str] | None = None) -> str:
    """The extension of an output path, or a one-line error: a known extension, in a folder that
    exists and can be written; ``refused`` says why an extension that looks right is not one."""
    ext = os.path.splitext(path)[1].lower()
    if refused and ext in refused:
        raise OutputError(f"{path}: {refused[ext]}")
    if ext not in allowed:
        raise OutputError(f"{path}: unsupported output format '{ext or '(none)'}' (use {', '.join(allowed)})")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise OutputError(f"{path}: the folder {d} does not exist")
    if not os.access(d, os.W_OK):
        raise OutputError(f"{path}: the folder {d} is not writable")
    return ext


def check_not_overwriting(outputs: dict[str, str | None], inputs: dict[str, str | None]) -> None:
    """Refuse an output path that is one of the run's inputs, or another of its outputs: writing it
    would destroy what the run reads (``-o`` naming the rig file itself replaced the user's rig)."""
    def same(a: str, b: str) -> bool:
        try:
            return os.path.samefile(a, b)
        except OSError:  # one does not exist yet
            return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))

    named = [(n, p) for n, p in outputs.items() if p]
    for k, (name, path) in enumerate(named):
        for other, ipath in [*((n, p) for n, p in inputs.items() if p), *named[:k]]:
            if same(path, ipath):
                raise OutputError(f"{path}: {name} would overwrite {other}; write it to another file")


# --- bone maps --------------------------------------------------------------------------------------

def load_bone_map(path: str) -> dict[str, str]:
    """``{role: bone}`` (roles and finger bones, :data:`.humanoid.FINGER_ROLES`), or a preset saved
    by the panel (``{"format": "avatargo-bone-map", "bones": {...}}``)."""
    data = read_json(path, "bone map", MappingError)
    if isinstance(data, dict) and data.get("format") == BONE_MAP_FORMAT:
        data = data.get("bones")
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise MappingError(f"{path}: the bone map must be a JSON object of role -> bone name strings")
    bad = [k for k in data if k not in ALL_ROLES and k not in FINGER_ROLES]
    if bad:
        names = ", ".join(map(json.dumps, bad))  # quoted: a name with a newline stays on one line
        raise MappingError(f"{path}: unknown role(s) {names} (known: {', '.join(sorted(ALL_ROLES))}, and a "
                           "finger's bones as left_index_1 .. left_index_3, thumb to little)")
    return data


def save_bone_map(path: str, rig_name: str, bones: dict[str, str]) -> None:
    """A mapping preset (the panel's *Save Mapping Preset*), readable by :func:`load_bone_map`."""
    write_json_atomic(path, {"format": BONE_MAP_FORMAT, "version": 1, "rig": rig_name, "bones": dict(bones)})


# --- calibrations -----------------------------------------------------------------------------------

def load_calibration(path: str) -> Calibration:
    """A calibration file, or the calibration inside a report (``avatargo retarget --report``)."""
    data = read_json(path, "calibration", CalibrationError)
    if isinstance(data, dict) and isinstance(data.get("calibration"), dict):
        data = data["calibration"]  # a report holds one
    return Calibration.from_json(data, source=path)


def save_calibration(path: str, calib: Calibration) -> None:
    """The one writer of calibration files: the panel's *Save Calibration* and the file beside a take."""
    write_json_atomic(path, calib.to_json())
