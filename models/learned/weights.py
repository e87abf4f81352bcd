"""The shipped weights of the learned modules: one numpy ``.npz`` file per module group in the
folder of a perception stack, ``models/weights/<stack>/`` (or the folder ``$V2X_WEIGHTS`` names,
for every stack), loaded by default.

A stack is what was trained on one kind of perception output: ``lidar`` the BEV detector and the
modules trained on its detections and features, ``emulated`` the modules trained on boxes alone
(the emulated and results backends). Each backend names its stack (``weights_stack``), and the
nodes load their modules from it.

A file holds one array per parameter under ``<module>/<state_dict key>`` and the group's meta as
JSON under ``__meta__``, with the format number beside it. It is read with
``allow_pickle=False``, so loading never runs code from the file, and without torch: the nodes
run the networks on numpy (``models.learned.nets``). A missing, corrupt or mismatched file is a
``WeightsError`` that names the file and what is wrong with it.
"""
from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .nets import Params

FORMAT = 2
NODE_THREADS = 1  # a node's inference batches are small, and the two nodes may share a machine
SHIPPED_DIR = Path(__file__).resolve().parent.parent / "weights"
STACKS = ("emulated", "lidar")
DEFAULT_STACK = "emulated"   # where a caller names none (the stack of the emulated and results backends)
_META, _FORMAT = "__meta__", "__format__"


class WeightsError(RuntimeError):
    def __init__(self, path: Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = path


def weights_dir(stack: str = DEFAULT_STACK) -> Path:
    if stack not in STACKS:
        raise ValueError(f"no weights stack {stack!r} (stacks: {', '.join(STACKS)})")
    return Path(os.environ.get("V2X_WEIGHTS") or SHIPPED_DIR / stack)


def weights_path(group: str, directory: Path | None = None) -> Path:
    return (directory or weights_dir()) / f"{group}.npz"


def save(group: str, modules: dict[str, Any], meta: dict, directory: Path | None = None) -> Path:
    """Write torch ``modules``' ``state_dict``s, or a module's arrays as they are (the detector's
    graph), atomically, so a reader never loads half a file."""
    path = weights_path(group, directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{name}/{key}": value if isinstance(value, np.ndarray) else value.detach().cpu().numpy()
              for name, module in modules.items()
              for key, value in (module.items() if isinstance(module, dict) else module.state_dict().items())}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays, **{_META: np.array(json.dumps(meta)), _FORMAT: np.array(FORMAT)})
    os.replace(tmp, path)
    return path


def read(group: str, names: list[str], directory: Path | None = None) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """The state of each module in ``names`` (key -> float32 array) and the file's meta."""
    path = weights_path(group, directory)
    if not path.is_file():
        raise WeightsError(path, "weights file missing (train with `python -m training --all`)")
    try:
        with np.load(path, allow_pickle=False) as blob:
            arrays = {key: blob[key] for key in blob.files}
        fmt, meta = int(arrays.pop(_FORMAT)), json.loads(str(arrays.pop(_META)))
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError) as e:
        raise WeightsError(path, f"not a readable weights file ({type(e).__name__}: {e})") from None
    if fmt != FORMAT:
        raise WeightsError(path, f"weights file of format {fmt}, not {FORMAT}")
    state: dict[str, dict[str, np.ndarray]] = {}
    for key, value in arrays.items():
        name, _, param = key.partition("/")
        state.setdefault(name, {})[param] = value
    for name in names:
        if name not in state:
            raise WeightsError(path, f"no weights for module {name!r} (has {sorted(state)})")
    return {name: state[name] for name in names}, meta


# a network's name, its forward pass on one row of zeros, and the width that row's output must have
Probe = tuple[str, Callable[[], np.ndarray], int]


def read_params(group: str, names: list[str], probes: Callable[[dict[str, Params]], list[Probe]],
                directory: Path | None = None) -> tuple[dict[str, Params], dict]:
    """``read``, each module's state as the tree its forward pass takes. Every probe runs once:
    weights that do not fit their networks are found here, not in the middle of a run."""
    state, meta = read(group, names, directory)
    params = {name: Params(arrays) for name, arrays in state.items()}
    for name, forward, width in probes(params):
        try:
            shape = forward().shape
        except (ValueError, AttributeError, KeyError, IndexError) as e:
            raise WeightsError(weights_path(group, directory), f"weights of {name!r} do not fit the network: {e}") \
                from None
        if shape != (1, width):
            raise WeightsError(weights_path(group, directory), f"{name!r} gives shape {shape}, not (1, {width})")
    return params, meta


def use_node_threads() -> None:
    """The BLAS and OpenCV threads a node process runs its networks with (OpenCV runs the
    detector's graph). Each node sets them at start (and so does what times the nodes' path);
    loading weights never does, so a program that imports the modules keeps its own setting."""
    import cv2
    from threadpoolctl import threadpool_limits

    threadpool_limits(NODE_THREADS, user_api="blas")
    cv2.setNumThreads(NODE_THREADS)
