"""What a PyTorch YOLO checkpoint is, found without unpickling it.

A ``.pt`` checkpoint is a zip archive around a pickle, and unpickling runs whatever callables the
pickle names: it is code, not data. :func:`inspect_checkpoint` reads the pickle's opcodes without
executing them, checks the archive is whole, and tells which framework wrote it from the classes it
references (``models.*`` or ``yolov5.models.*`` for the original YOLOv5 tree, ``ultralytics.*`` for
ultralytics).
Loading is left to the framework backends, which refuse unless the caller passed an explicit trust
flag (:func:`require_trust`). This module never imports torch.
"""

from __future__ import annotations

import _compat_pickle
import pickletools
import zipfile
from dataclasses import dataclass
from pathlib import Path

from sotif.data.limits import check_pickle_size
from sotif.errors import InputError

FRAMEWORKS = ("yolov5", "ultralytics")
TRUST_FLAG = "--trust-checkpoint"


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    framework: str            # "yolov5" or "ultralytics"
    globals: frozenset[str]   # "module qualname" of every callable the pickle would import

    @property
    def classes(self) -> list[str]:
        """The non-torch classes the pickle would instantiate, for messages."""
        names = (g.replace(" ", ".") for g in self.globals
                 if not g.startswith(("torch", "collections", "__builtin__", "builtins", "numpy", "_codecs")))
        return sorted(names, key=lambda n: (not n.endswith("Model"), n))  # the network class first


def _pickle_globals(data: bytes, source: str) -> frozenset[str]:
    found: set[str] = set()
    strings: list[str] = []  # STACK_GLOBAL (protocol >= 4) takes module and name from the stack
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name == "GLOBAL":
                found.add(arg)
            elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8"):
                strings.append(arg)
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.add(f"{strings[-2]} {strings[-1]}")
    except (ValueError, EOFError) as exc:  # pickletools' own errors for a damaged stream
        raise InputError(f"corrupt checkpoint: its pickle is damaged ({exc})", source=source) from None
    return frozenset(found)


def inspect_checkpoint(path: str | Path) -> CheckpointInfo:
    """Validate a ``.pt`` archive and identify its framework, executing nothing from it."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError("checkpoint not found", source=source)
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if not pickles:
                raise InputError("not a PyTorch checkpoint: the archive holds no data.pkl", source=source)
            # Checked before anything is decompressed: the declared size bounds what zipfile inflates.
            check_pickle_size(archive.getinfo(pickles[0]).file_size, source)
            bad = archive.testzip()  # CRC of every member: catches a damaged or half-copied file
            if bad is not None:
                raise InputError(f"corrupt checkpoint: archive member {bad} fails its checksum", source=source)
            data = archive.read(pickles[0])
    except zipfile.BadZipFile:
        raise InputError(
            "corrupt or truncated checkpoint: not a readable zip archive (PyTorch >= 1.6 format)", source=source,
        ) from None
    except (OSError, EOFError) as exc:
        raise InputError(f"cannot read checkpoint ({exc})", source=source) from None
    found = _pickle_globals(data, source)
    modules = {g.split(" ", 1)[0] for g in found}
    if any(m == "ultralytics" or m.startswith("ultralytics.") for m in modules):
        framework = "ultralytics"
    elif any(m.startswith(("models.", "yolov5.models.")) for m in modules):
        framework = "yolov5"  # the repository's tree, or the yolov5 package's (members sotif trained)
    else:
        raise InputError(
            "not a YOLOv5 or ultralytics detection checkpoint (it references no models.* or ultralytics.* classes)",
            source=source,
        )
    return CheckpointInfo(path, framework, found)


def _imported_name(found: str) -> str:
    """``module qualname`` as unpickling in Python 3 would import it (``__builtin__`` is ``builtins``)."""
    module, name = found.split(" ", 1)
    module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
    return f"{_compat_pickle.IMPORT_MAPPING.get(module, module)}.{name}"


def require_trust(info: CheckpointInfo, trusted: bool) -> None:
    """Refuse to unpickle ``info`` unless the caller explicitly trusts it. The message lists every
    global the pickle would import, ``builtins.*`` and ``torch.*`` included: a payload hides behind
    the network class (``builtins.exec`` beside ``models.yolo.Model``), and the user deciding to
    trust the file must see all of it."""
    if trusted:
        return
    names = sorted(_imported_name(g) for g in info.globals)
    raise InputError(
        f"refusing to load this {info.framework} checkpoint: it is a pickle, and loading it would call "
        f"the {len(names)} globals it names ({', '.join(names)}). Pass {TRUST_FLAG} only if you trust "
        "where the file came from", source=str(info.path),
    )
