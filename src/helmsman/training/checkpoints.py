"""Files that must never be half-written: one atomic write, and checkpoints built on it.

A file is written to a temporary file in its own folder, flushed to disk and renamed over the old
one (``os.replace`` is atomic on POSIX and Windows), so a crash mid-write leaves the previous file
intact. Checkpoints hold tensors and plain values and load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile
from pathlib import Path

import torch

from helmsman.errors import HelmsmanError

CHECKPOINT_FORMAT = 1


def atomic_write(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically (text as UTF-8), with the umask's permissions."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes 0600; a plain open() would honour the umask
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write ``payload`` atomically with ``torch.save``; adds the format version."""
    buffer = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **payload}, buffer)
    atomic_write(path, buffer.getvalue())


def load_checkpoint(path: str | os.PathLike, algo: str | None = None,
                    env_id: str | None = None) -> dict:
    """Load a checkpoint, with one-sentence errors for missing, corrupt or mismatched files.

    ``algo`` and ``env_id``, when given, must match what the checkpoint was trained on.
    """
    path = Path(path)
    if not path.is_file():
        raise HelmsmanError(f"checkpoint {str(path)!r} does not exist; train first or pass the "
                            "right run folder.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise HelmsmanError(f"checkpoint {str(path)!r} {_unreadable(path, exc)}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise HelmsmanError(
            f"{str(path)!r} is not a helmsman checkpoint of format {CHECKPOINT_FORMAT}."
        )
    if algo is not None and payload.get("algo") != algo:
        raise HelmsmanError(f"checkpoint {str(path)!r} is from algorithm "
                            f"{payload.get('algo')!r}, not {algo!r}.")
    if env_id is not None and payload.get("env_id") != env_id:
        raise HelmsmanError(f"checkpoint {str(path)!r} was trained on "
                            f"{payload.get('env_id')!r}, not {env_id!r}.")
    return payload


def _unreadable(path: Path, exc: Exception) -> str:
    """Why ``path`` did not load, and what to do instead."""
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
        if "policy.pth" in names or "data" in names:
            return ("is a Stable-Baselines3 model (.zip), not a helmsman checkpoint; load it with "
                    "SB3's Model.load, or train with helmsman.")
    if path.name == "best.pt":
        advice = "train again, or load the run's last.pt with checkpoint='last' (--checkpoint last)"
    else:
        advice = ("train again (a fresh --run-dir); best.pt in its folder still holds the best "
                  "policy for evaluate and export, but it cannot resume a run")
    return f"is corrupt or truncated ({type(exc).__name__}); {advice}."
