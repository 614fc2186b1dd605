"""fleetmesh connector for MQTT devices (paho-mqtt 2.x, MQTT 3.1.1 and 5), with a built-in VDA 5050 v2 profile.

Configured by a ``type: mqtt`` block (see :class:`MQTTConfig`); :mod:`.broker`
starts a local broker for tests and demos. Exceptions derive from
:class:`MQTTError` (hierarchy in :mod:`fleetmesh.connectors.mqtt.errors`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.sdk import lazy_exports

if TYPE_CHECKING:
    from fleetmesh.connectors.mqtt.config import (
        CommandConfig,
        MQTTConfig,
        ReplyConfig,
        SubscriptionConfig,
        TLSConfig,
        VDA5050Config,
    )
    from fleetmesh.connectors.mqtt.connector import MQTTConnector
    from fleetmesh.connectors.mqtt.errors import (
        BrokerConnectError,
        BrokerStartError,
        MQTTError,
        NotConnectedError,
        PayloadDecodeError,
        PayloadError,
        PublishError,
        RobotIdError,
    )

__all__ = [
    "BrokerConnectError",
    "BrokerStartError",
    "CommandConfig",
    "MQTTConfig",
    "MQTTConnector",
    "MQTTError",
    "NotConnectedError",
    "PayloadDecodeError",
    "PayloadError",
    "PublishError",
    "ReplyConfig",
    "RobotIdError",
    "SubscriptionConfig",
    "TLSConfig",
    "VDA5050Config",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
