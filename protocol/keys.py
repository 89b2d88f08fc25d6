"""Every Zenoh key expression zenvio uses, built in one place (ARCHITECTURE.md "Wire protocol").

    zv/<fleet>/agent/<id>/{state,keyframe,window,info}   publications (message per key)
    zv/<fleet>/agent/<id>/history                         queryable (HistoryRequest,
                                                          FeatureHistoryRequest)
    zv/<fleet>/agent/<id>/sensors/{init,imu,camera}       live sensor streams (tracked frames)
    zv/<fleet>/agent/<id>/sensors/calibration             SensorCalibration (no initial state)
    zv/<fleet>/agent/<id>/sensors/{image,image_raw}       raw images: foxglove.CompressedImage
                                                          (png / jpeg) / foxglove.RawImage (mono8)
    zv/<fleet>/hub/{merge,history}                        hub publication / queryable
    zv/<fleet>/alive/{agent,hub}/<id>                     liveliness tokens (join / leave)

Fleet names and ids are single key chunks: letters, digits, '-', '_', '.', not starting
with '@' (reserved by zenoh) and never containing '/', '*', '$', '#', '?' (ARCHITECTURE.md "Zenoh").
"""
from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "zv"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")

# Which message type travels on which agent topic.
# AgentInfo.capabilities of an agent whose history queryable also answers
# ``?kind=keyframe`` (HistoryRequest time range -> Keyframe replies): what hub recovery uses.
KEYFRAME_HISTORY_CAPABILITY = "keyframe_history"
AGENT_TOPICS: dict[str, str] = {
    "state": "StateSummary",
    "keyframe": "Keyframe",
    "window": "HistoryWindow",
    "info": "AgentInfo",
}
# Live sensor streams: zv/<fleet>/agent/<id>/sensors/<channel> (not matched by the
# agents' zv/<fleet>/agent/*/* subscription, so peers never receive raw sensor data).
SENSOR_CHANNELS: dict[str, str] = {"init": "SensorInit", "imu": "ImuSamples", "camera": "CameraObservations",
                                   "calibration": "SensorCalibration"}
# Raw camera images (README "Live images"): plain Foxglove protobuf messages (package
# foxglove, foxglove-schemas-protobuf), no zenvio CRC, so any language's protobuf writes
# them; timestamp = the image's time on the device's clock (the IMU's), frame_id free.
# An optional 8-byte attachment holds the publisher's wall clock at the put (int64 LE ns
# since the Unix epoch): the agent's publish -> estimate latency. message_type_for_key
# gives None for these (they are not zenvio.v1 messages).
IMAGE_CHANNELS: dict[str, str] = {"image": "foxglove.CompressedImage", "image_raw": "foxglove.RawImage"}
HUB_TOPICS: dict[str, str] = {"merge": "MergeResult"}
ROLES = ("agent", "hub")


def validate_name(value: str, what: str = "name") -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ValueError naming it."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(
            f"{what} {value!r} is not a valid key chunk: use 1-64 letters, digits, '-', '_' or '.'"
            " (no '/', '*', '$', '#', '?', spaces, or a leading '@')"
        )
    return value


def agent_key(fleet: str, agent_id: str, topic: str) -> str:
    """zv/<fleet>/agent/<id>/<topic>, topic in AGENT_TOPICS or 'history'."""
    if topic not in AGENT_TOPICS and topic != "history":
        raise ValueError(f"unknown agent topic {topic!r} (expected one of {sorted(AGENT_TOPICS) + ['history']})")
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/agent/{validate_name(agent_id, 'agent id')}/{topic}"


def sensor_key(fleet: str, agent_id: str, channel: str) -> str:
    """zv/<fleet>/agent/<id>/sensors/<channel>, channel in SENSOR_CHANNELS."""
    if channel not in SENSOR_CHANNELS and channel not in IMAGE_CHANNELS and channel != "*":
        raise ValueError(f"unknown sensor channel {channel!r} (expected one of "
                         f"{sorted(SENSOR_CHANNELS) + sorted(IMAGE_CHANNELS)})")
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/agent/{validate_name(agent_id, 'agent id')}/sensors/{channel}"


def agent_history_key(fleet: str, agent_id: str) -> str:
    return agent_key(fleet, agent_id, "history")


def all_agents_key(fleet: str, topic: str = "*") -> str:
    """Subscription key for a topic of every agent: zv/<fleet>/agent/*/<topic>."""
    if topic != "*" and topic not in AGENT_TOPICS:
        raise ValueError(f"unknown agent topic {topic!r}")
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/agent/*/{topic}"


def hub_key(fleet: str, topic: str) -> str:
    """zv/<fleet>/hub/{merge,history}."""
    if topic not in HUB_TOPICS and topic != "history":
        raise ValueError(f"unknown hub topic {topic!r} (expected 'merge' or 'history')")
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/hub/{topic}"


def alive_key(fleet: str, role: str, member_id: str) -> str:
    """Liveliness token key zv/<fleet>/alive/<role>/<id>."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (expected 'agent' or 'hub')")
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/alive/{role}/{validate_name(member_id, 'id')}"


def alive_all_key(fleet: str) -> str:
    """Liveliness subscription for every member of a fleet."""
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/alive/**"


def fleet_all_key(fleet: str) -> str:
    """Everything of one fleet (for `zenvio record`)."""
    return f"{ROOT}/{validate_name(fleet, 'fleet')}/**"


@dataclass(frozen=True)
class ParsedKey:
    """What a zenvio key names: fleet, kind ('agent' | 'hub' | 'alive'), member id
    (None for hub topics), topic (or role for 'alive'), and the message type or None."""

    fleet: str
    kind: str
    member: str | None
    topic: str
    message_type: str | None


def parse_key(key: str) -> ParsedKey:
    """Inverse of the builders; raises ValueError for a key that is not zenvio's."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ValueError(f"not a zenvio key: {key!r}")
    fleet, kind = parts[1], parts[2]
    if kind == "agent" and len(parts) == 5:
        topic = parts[4]
        if topic in AGENT_TOPICS or topic == "history":
            return ParsedKey(fleet, "agent", parts[3], topic, AGENT_TOPICS.get(topic))
    elif kind == "agent" and len(parts) == 6 and parts[4] == "sensors" and parts[5] in SENSOR_CHANNELS:
        return ParsedKey(fleet, "sensors", parts[3], parts[5], SENSOR_CHANNELS[parts[5]])
    elif kind == "agent" and len(parts) == 6 and parts[4] == "sensors" and parts[5] in IMAGE_CHANNELS:
        return ParsedKey(fleet, "sensors", parts[3], parts[5], None)
    elif kind == "hub" and len(parts) == 4 and parts[3] in (*HUB_TOPICS, "history"):
        return ParsedKey(fleet, "hub", None, parts[3], HUB_TOPICS.get(parts[3]))
    elif kind == "alive" and len(parts) == 5 and parts[3] in ROLES:
        return ParsedKey(fleet, "alive", parts[4], parts[3], None)
    raise ValueError(f"not a zenvio key: {key!r}")


def message_type_for_key(key: str) -> str | None:
    """The message type published on ``key`` (None for liveliness / queryables / foreign keys)."""
    try:
        return parse_key(key).message_type
    except ValueError:
        return None
