"""Events as structlog JSON lines on stdout, which journald stores as they are.

The line's ``event`` key is the event's kind, as in every other event stream,
so `journalctl -u canspoofd -o cat | jq 'select(.logger == "events")'` gives
the same objects as the alert socket, plus structlog's level and timestamp.
"""

from __future__ import annotations

from canspoofd.log import get_logger
from canspoofd.model.events import ALERT_KINDS, Event


class LogSink:
    def __init__(self) -> None:
        self._log = get_logger("events")

    def publish(self, event: Event) -> None:
        body = event.to_dict()
        kind = body.pop("event")
        # Alerts at warning level, so `journalctl -p warning` shows exactly what matters.
        if kind in ALERT_KINDS:
            self._log.warning(kind, **body)
        else:
            self._log.info(kind, **body)

    def close(self) -> None:
        pass
