"""Files a run writes, shared by every layer that writes one."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ssmp_ctrl.errors import ConfigError


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


# --- the path options (argparse types) of every command that writes or reads files ---------
def out_dir(text: str) -> Path:
    """An output directory: an existing directory, or a path that can be created."""
    path = Path(text)
    if not text or "\0" in text:
        raise argparse.ArgumentTypeError(f"not a path: {text!r}")
    _statable(path, text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: exists and is not a directory")
    return path


def _statable(path: Path, text: str) -> None:
    """A path the OS can look up (missing is fine; a name too long, say, is not)."""
    try:
        path.stat()
    except (FileNotFoundError, NotADirectoryError):
        pass
    except OSError as exc:
        shown = text if len(text) <= 60 else text[:57] + "..."
        raise argparse.ArgumentTypeError(f"{shown}: {exc.strerror or exc}") from None


def ensure_out_dir(path: Path) -> Path:
    """Create the output directory now (before any bus or plant), or a one-line error."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the output directory: {exc.strerror}") from None
    except ValueError as exc:  # e.g. an embedded NUL
        raise ConfigError(f"{path!s:.80}: not a usable path: {exc}") from None
    return path


def existing_file(text: str) -> Path:
    path = Path(text)
    if "\0" in text or not text:
        raise argparse.ArgumentTypeError(f"not a path: {text!r}")
    _statable(path, text)
    return path
