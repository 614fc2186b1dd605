"""The MQTT connector's exceptions.

Hierarchy::

    MQTTError                     root of everything this package raises
    ├── BrokerConnectError        the broker could not be reached or refused the connection
    ├── NotConnectedError         a publish while the connection to the broker is down
    ├── PublishError              the broker did not acknowledge a publish in time
    ├── PayloadError              a payload that cannot be used (also a ValueError)
    │   ├── PayloadDecodeError    not JSON, not text in the declared encoding, no regex match, too large
    │   └── RobotIdError          no robot id in it, or one that is not a valid key segment
    └── BrokerStartError          the test/demo broker (:mod:`.broker`) did not start

Each :class:`PayloadError` has a short ``category`` (``bad_json``, ``too_deep``,
``bad_text``, ``no_match``, ``too_large``, ``robot_id``) used as the counter and log key.
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import ConnectorError

__all__ = [
    "BrokerConnectError",
    "BrokerStartError",
    "MQTTError",
    "NotConnectedError",
    "PayloadDecodeError",
    "PayloadError",
    "PublishError",
    "RobotIdError",
]


class MQTTError(ConnectorError):
    """Root of the MQTT connector's errors."""

    category = "mqtt"


class BrokerConnectError(MQTTError):
    """The broker could not be reached, or it refused the connection (CONNACK reason)."""


class NotConnectedError(MQTTError):
    """A publish was attempted while the connection to the broker is down."""


class PublishError(MQTTError):
    """A publish was not acknowledged by the broker."""


class PayloadError(MQTTError, ValueError):
    """A received payload cannot be used."""

    category = "payload"

    def __init__(self, message: str, category: str | None = None):
        super().__init__(message)
        if category is not None:
            self.category = category


class PayloadDecodeError(PayloadError):
    """A payload is not in the declared format (bad or too deeply nested JSON, bad text encoding, no regex
    match, too large)."""

    category = "bad_payload"


class RobotIdError(PayloadError):
    """The robot id is missing from a message, or it is not a valid key segment."""

    category = "robot_id"


class BrokerStartError(MQTTError):
    """The local broker started by :func:`fleetmesh.connectors.mqtt.broker.start_broker` did not come up."""
