"""The data set's object types and the four classes this project reports."""
from __future__ import annotations

CLASSES = ("car", "bicycle", "pedestrian", "traffic_cone")
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}
# the data-set type a file names each class by, where the project writes label-schema files
CLASS_TYPE = {"car": "Car", "bicycle": "Cyclist", "pedestrian": "Pedestrian", "traffic_cone": "Trafficcone"}

TYPE_TO_CLASS = {
    "car": "car", "van": "car", "truck": "car", "bus": "car",
    "cyclist": "bicycle", "tricyclist": "bicycle", "motorcyclist": "bicycle",
    "pedestrian": "pedestrian",
    "trafficcone": "traffic_cone",
}


def class_of(raw_type: str) -> str | None:
    """The reported class of a data-set type, or None for ignored types (e.g. Barrowlist)."""
    return TYPE_TO_CLASS.get(raw_type.replace("_", "").replace(" ", "").lower())
