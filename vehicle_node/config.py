"""What a vehicle-node run is asked to do (``vehicle-node``'s flags)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from models.fusion_modes import DEFAULT as DEFAULT_FUSION
from models.perception import DEFAULT as DEFAULT_PERCEPTION
from protocol.auth import Verifier
from protocol.transport import VEHICLE, ZenohSettings

from .link import Corruption, LinkModel


@dataclass(kw_only=True)
class VehicleConfig:
    scene: str | None = None
    report: Path | None = None
    fusion: str = DEFAULT_FUSION      # the fusion mode (models.fusion_modes)
    link: LinkModel = field(default_factory=LinkModel)
    corruption: Corruption = field(default_factory=Corruption)
    flow: bool = True
    dump: Path | None = None
    video: Path | None = None
    record: Path | None = None         # store every received message as it arrived
    replay: Path | None = None         # rerun from such a recording, without zenoh
    verifier: Verifier | None = None   # accept only frames signed by a trusted key
    max_age_ms: float = 1500.0         # older frames are never used
    clock: str | None = None       # None: the infrastructure's
    rate: float | None = None
    seed: int = 0
    vehicle_id: str = "ego"
    units: int | None = None           # lockstep: units to wait for; None: the data set's for this vehicle
    wait_infra_s: float = 15.0
    wait_ready_s: float = 600.0        # a unit that says it is getting ready is waited for this long at most
    verbose: bool = False
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings.for_role(VEHICLE))
    rotation_aware: bool = True        # univ2x: the rotation-aware query transform (the ablation turns it off)
    fusion_mlp: bool = False           # univ2x: the learned agent fusion of matched pairs (--fusion-mlp)
    age_trust: bool = True             # every mode: a unit's frame trusted by its age (the control turns it off)
    pose_correction: bool = True       # every mode: a unit's pose error corrected (the control turns it off)
    perception: str = DEFAULT_PERCEPTION   # the backend, NAME[:ARG] (models.perception)
    perception_cache: bool = False         # its own perception through the cache (models.perception.cache)
