"""What the learned networks' forward passes are written in, once for two array backends.

A forward pass is a function ``f(ops, p, *inputs)``: ``ops`` the array operations, ``p`` the
network's parameters as a tree read by attribute and index (``p.net[2].weight``). The nodes run
it on numpy (``NUMPY``, parameters from ``weights.read_params``), so a node process never
imports torch and starts in about a second; training runs the same function on torch
(``models.learned.trainable``: the torch modules are the tree). The parameter names are those of
the torch modules' ``state_dict``.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

# Abramowitz and Stegun 7.1.26: |error| < 1.5e-7, under float32's resolution of GELU's output.
# Not scipy.special.erf: importing it is a third of a node's start.
_ERF_P = 0.3275911
_ERF_A = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def erf(x: np.ndarray) -> np.ndarray:
    a = np.abs(x).astype(np.float64)
    t = 1.0 / (1.0 + _ERF_P * a)
    poly = t * (_ERF_A[0] + t * (_ERF_A[1] + t * (_ERF_A[2] + t * (_ERF_A[3] + t * _ERF_A[4]))))
    return np.sign(x) * (1.0 - poly * np.exp(-a * a))


class Params:
    """A network's parameters from a flat ``state_dict`` (``"net.0.weight"`` ...) as a tree."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self._children: dict[str, Any] = {}
        grouped: dict[str, dict[str, np.ndarray]] = {}
        for key, array in arrays.items():
            head, _, rest = key.partition(".")
            if rest:
                grouped.setdefault(head, {})[rest] = array
            else:
                self._children[head] = array
        self._children.update({head: Params(sub) for head, sub in grouped.items()})

    def __getattr__(self, name: str):
        try:
            return self.__dict__["_children"][name]
        except KeyError:
            raise AttributeError(f"no parameter {name!r}") from None

    def __getitem__(self, index: int):
        return self._children[str(index)]


class NumpyOps:
    """The operations a forward pass uses, on float32 numpy arrays."""

    @staticmethod
    def array(x) -> np.ndarray:
        return np.asarray(x, np.float32)

    @staticmethod
    def linear(p, x: np.ndarray) -> np.ndarray:
        """torch's ``nn.Linear``: ``p.weight`` (out, in), ``p.bias`` (out,)."""
        return x @ p.weight.T + p.bias

    @staticmethod
    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs, axis=1)

    @staticmethod
    def relu(x: np.ndarray) -> np.ndarray:
        return np.maximum(x, np.float32(0.0))

    @staticmethod
    def gelu(x: np.ndarray) -> np.ndarray:
        return (0.5 * x * (1.0 + erf(x * np.float32(1.0 / np.sqrt(2.0))))).astype(np.float32)

    @staticmethod
    def tanh(x: np.ndarray) -> np.ndarray:
        return np.tanh(x)

    @staticmethod
    def sigmoid(x: np.ndarray) -> np.ndarray:
        return (1.0 / (1.0 + np.exp(-x))).astype(np.float32)

    @staticmethod
    def layer_norm(x: np.ndarray, eps: float = 1e-5) -> np.ndarray:
        """Over the last axis, without affine terms (torch's ``LayerNorm(..., elementwise_affine=False)``)."""
        centred = x - x.mean(axis=-1, keepdims=True)
        variance = (centred * centred).mean(axis=-1, keepdims=True)
        return (centred / np.sqrt(variance + np.float32(eps))).astype(np.float32)

    @staticmethod
    def max_over(x: np.ndarray, axis: int) -> np.ndarray:
        return x.max(axis=axis)

    @staticmethod
    def cummax(x: np.ndarray, axis: int) -> np.ndarray:
        return np.maximum.accumulate(x, axis=axis)

    @staticmethod
    def rows(x: np.ndarray, n: int) -> np.ndarray:
        """A (1, k) row repeated ``n`` times (an (n, k) array passes unchanged)."""
        return np.broadcast_to(x, (n, x.shape[1]))

    @staticmethod
    def stop_gradient(x: np.ndarray) -> np.ndarray:
        return x


NUMPY = NumpyOps()


def mlp(ops, p, x, layers: int, activation: Callable):
    """``layers`` linear layers with ``activation`` between them, stored as torch's
    ``nn.Sequential(Linear, act, Linear, act, ..., Linear)``: the linear layers at even indices."""
    for i in range(layers):
        x = ops.linear(p[2 * i], x)
        if i < layers - 1:
            x = activation(x)
    return x
