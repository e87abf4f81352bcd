"""The ego's recorded track: its world poses per frame and the driving command derived from them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dataset import VEHICLE, Dataset
from .geometry import invert, transform_points

COMMANDS = ("left", "straight", "right")
COMMAND_LOOKAHEAD_M = 30.0
COMMAND_LATERAL_M = 2.0


@dataclass(frozen=True)
class EgoTrack:
    """A sequence's vehicle frames in time order, with their LiDAR world poses."""

    frame_ids: tuple[str, ...]
    timestamps_us: np.ndarray   # (N,)
    T_veh_world: np.ndarray     # (N, 4, 4)

    @classmethod
    def of(cls, dataset: Dataset, sequence: str | None) -> "EgoTrack":
        frames = dataset.sequence_frames(VEHICLE, sequence)
        poses = np.stack([dataset.calibration(f).T_sensor_world for f in frames]) if frames else np.zeros((0, 4, 4))
        return cls(tuple(f.frame_id for f in frames),
                   np.array([f.pointcloud_timestamp for f in frames], dtype=np.int64), poses)

    def command(self, i: int) -> str:
        """Where the recorded route goes next, as UniAD derives it from the future trajectory,
        but by distance rather than time so that waiting at a junction does not hide a turn:
        the lateral offset, in frame ``i``, of the first future pose ``COMMAND_LOOKAHEAD_M``
        metres along (or the last one); beyond ``COMMAND_LATERAL_M`` it is a turn."""
        future = self.T_veh_world[i:, :2, 3]
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(future, axis=0), axis=1))])
        j = min(int(np.searchsorted(travelled, COMMAND_LOOKAHEAD_M)), len(future) - 1)
        lateral = transform_points(invert(self.T_veh_world[i]), self.T_veh_world[i + j, :3, 3][None])[0, 1]
        if lateral > COMMAND_LATERAL_M:
            return "left"
        if lateral < -COMMAND_LATERAL_M:
            return "right"
        return "straight"
