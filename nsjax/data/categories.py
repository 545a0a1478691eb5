"""Source class names -> `nsjax.vocab.CATEGORIES` codes.

nuScenes (23 annotation classes) -> nsjax:
  vehicle.car, vehicle.truck, vehicle.bus.bendy, vehicle.bus.rigid,
  vehicle.construction, vehicle.emergency.ambulance, vehicle.emergency.police,
  vehicle.trailer                                   -> vehicle
  vehicle.bicycle, vehicle.motorcycle               -> cyclist
  human.pedestrian.* (adult, child, construction_worker, personal_mobility,
  police_officer, stroller, wheelchair)             -> pedestrian
  movable_object.barrier                            -> barrier
  movable_object.trafficcone                        -> traffic_cone
  animal, movable_object.debris, movable_object.pushable_pullable,
  static_object.bicycle_rack, anything else         -> other
ScenarioNet object types (used when a track has no nuScenes class):
  VEHICLE -> vehicle, PEDESTRIAN -> pedestrian, CYCLIST -> cyclist,
  TRAFFIC_BARRIER -> barrier, TRAFFIC_CONE -> traffic_cone, else other.
"""

from __future__ import annotations

from nsjax import vocab

# The 23 annotation classes of nuScenes (its category.json), the names `from_nuscenes` reads.
NUSCENES_CATEGORIES = frozenset(
    {
        "animal",
        "human.pedestrian.adult",
        "human.pedestrian.child",
        "human.pedestrian.construction_worker",
        "human.pedestrian.personal_mobility",
        "human.pedestrian.police_officer",
        "human.pedestrian.stroller",
        "human.pedestrian.wheelchair",
        "movable_object.barrier",
        "movable_object.debris",
        "movable_object.pushable_pullable",
        "movable_object.trafficcone",
        "static_object.bicycle_rack",
        "vehicle.bicycle",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.car",
        "vehicle.construction",
        "vehicle.emergency.ambulance",
        "vehicle.emergency.police",
        "vehicle.motorcycle",
        "vehicle.trailer",
        "vehicle.truck",
    }
)

_SCENARIONET = {
    "VEHICLE": "vehicle",
    "PEDESTRIAN": "pedestrian",
    "CYCLIST": "cyclist",
    "TRAFFIC_BARRIER": "barrier",
    "TRAFFIC_CONE": "traffic_cone",
}


def from_nuscenes(name: str) -> int:
    """Code of a nuScenes category name (e.g. 'vehicle.car')."""
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        label = "cyclist"
    elif name.startswith("vehicle."):
        label = "vehicle"
    elif name.startswith("human.pedestrian"):
        label = "pedestrian"
    elif name == "movable_object.barrier":
        label = "barrier"
    elif name == "movable_object.trafficcone":
        label = "traffic_cone"
    else:
        label = "other"
    return vocab.code("category", label)


def from_scenarionet(object_type: str, nuscenes_name: str | None = None) -> int:
    """Code of a ScenarioNet track: its nuScenes class when known, else its object type."""
    if nuscenes_name and "." in nuscenes_name:
        return from_nuscenes(nuscenes_name)
    return vocab.code("category", _SCENARIONET.get(object_type, "other"))
