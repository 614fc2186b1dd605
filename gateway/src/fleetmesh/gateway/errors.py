"""The one base of every connector's errors.

Each connector package keeps its own hierarchy (``RestError``, ``MQTTError``,
``TcpError``, ``ModbusConnectorError``, ``Ros2Error``), rooted here, so that
the runtime and a plugin author can catch and count any of them the same way::

    except ConnectorError as exc:
        robot.failure(str(exc), exc.category)
"""

from __future__ import annotations

__all__ = ["ConnectorError"]


class ConnectorError(Exception):
    """A connector's failure; ``category`` is the short key it is counted and logged under
    (``timeout``, ``connection``, ``bad_json``, ...), refined by each subclass."""

    category: str = "connector"
