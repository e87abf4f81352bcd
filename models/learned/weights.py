"""The shipped weights of the learned modules: one torch file per module group in
``models/weights/`` (or the folder ``$V2X_WEIGHTS`` names), loaded by default.

A file holds ``{"format": FORMAT, "meta": {...}, "state": {module name: state_dict}}`` and is
read with ``weights_only=True``, so loading never runs code from the file. A missing, corrupt
or mismatched file is a ``WeightsError`` that names the file and what is wrong with it.

torch is imported by the functions that need it, not by this module: a node names
``WeightsError`` and opens its zenoh session before it pays the second or more torch takes.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import nn

FORMAT = 1
NODE_THREADS = 1  # a node's inference batches are small, and the two nodes may share a machine
SHIPPED_DIR = Path(__file__).resolve().parent.parent / "weights"


class WeightsError(RuntimeError):
    def __init__(self, path: Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = path


def weights_dir() -> Path:
    return Path(os.environ.get("V2X_WEIGHTS") or SHIPPED_DIR)


def weights_path(group: str, directory: Path | None = None) -> Path:
    return (directory or weights_dir()) / f"{group}.pt"


def save(group: str, modules: dict[str, nn.Module], meta: dict, directory: Path | None = None) -> Path:
    """Write atomically, so a reader never loads half a file."""
    import torch

    path = weights_path(group, directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".pt.tmp")
    torch.save({"format": FORMAT, "meta": meta, "state": {k: m.state_dict() for k, m in modules.items()}}, tmp)
    os.replace(tmp, path)
    return path


def load_into(group: str, modules: dict[str, nn.Module], directory: Path | None = None) -> dict:
    """Fill ``modules`` from the group's file and put them in eval mode; returns the file's meta."""
    import torch

    path = weights_path(group, directory)
    if not path.is_file():
        raise WeightsError(path, "weights file missing (train with `python -m training --all`)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file: all mean the same here
        raise WeightsError(path, f"not a readable weights file ({type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or not isinstance(blob.get("state"), dict):
        raise WeightsError(path, f"not a weights file of format {FORMAT}")
    for name, module in modules.items():
        if name not in blob["state"]:
            raise WeightsError(path, f"no weights for module {name!r} (has {sorted(blob['state'])})")
        try:
            module.load_state_dict(blob["state"][name])
        except (RuntimeError, TypeError, ValueError) as e:
            raise WeightsError(path, f"weights of {name!r} do not fit the module: {e}") from None
        module.eval()
    return blob.get("meta", {})


def use_node_threads() -> None:
    """Torch's threads as a node process runs its modules. Each node sets them at start (and so
    does what times or trains on the nodes' path); loading weights never does, so a program
    that imports the modules keeps its own setting."""
    import torch

    torch.set_num_threads(NODE_THREADS)
