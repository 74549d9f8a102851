"""Recorded arms and predictions as arrays: what the online scoring reads from bags.

Pure data (no ROS): the observed shoulder, elbow and wrist of one person namespace, and one
decoded ``prediction/distribution`` message. The bag readers that fill them live with the
tools (:mod:`reach_tools.rerun_view`); the online core fills :class:`RecordedPrediction`
directly (:mod:`reach_eval.online_replay`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
import re

import numpy as np
from numpy.typing import NDArray

JOINTS = ('shoulder', 'elbow', 'wrist')
_POSE_RE = re.compile(r'^(?P<ns>/.+)/(?P<joint>shoulder|elbow|wrist)/pose$')


@dataclass(frozen=True, eq=False)
class ObservedArm:
    """Samples of one namespace where all three joints have the same stamp.

    Attributes
    ----------
    namespace : str
        E.g. ``'/adl003/right'``.
    stamps_ns : numpy.ndarray, shape (n,), int64
        Header stamps, ns.
    joints_m : numpy.ndarray, shape (n, 3, 3)
        Shoulder, elbow, wrist per sample, world frame, m.

    """

    namespace: str
    stamps_ns: NDArray[np.int64]
    joints_m: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class RecordedPrediction:
    """One decoded ``prediction/distribution`` message.

    Attributes
    ----------
    stamp_ns : int
        Header stamp (newest observation used), ns.
    receive_ns : int
        The recorder's receive time (the bag's log time), ns.
    t_s : numpy.ndarray, shape (m,)
        Step times after the stamp, s.
    means_m : numpy.ndarray, shape (m, P, 3)
    covariances_m2 : numpy.ndarray, shape (m, P, 3, 3)
    points : tuple of int
        Tracked point ids of axis 1 (0 shoulder, 1 elbow, 2 wrist).

    """

    stamp_ns: int
    receive_ns: int
    t_s: NDArray[np.float64]
    means_m: NDArray[np.float64]
    covariances_m2: NDArray[np.float64]
    points: tuple[int, ...]

    def point(self, point_id: int) -> int:
        """Return the index along axis 1 of a tracked point id (ValueError if absent)."""
        return self.points.index(point_id)


def pose_namespaces(topics: Iterable[str]) -> list[str]:
    """Return the namespaces that have all three pose topics, sorted."""
    found: dict[str, set[str]] = {}
    for topic in topics:
        match = _POSE_RE.match(topic)
        if match:
            found.setdefault(match['ns'], set()).add(match['joint'])
    return sorted(ns for ns, joints in found.items() if joints == set(JOINTS))
