"""The station daemon (`rig serve`): a long-running service that owns the station, watches
the fixture for probes, runs procedures one at a time through ``procedures.execute``, and
serves an HTTP API, a live event stream and the operator page.

- ``service.StationService``: the station's owner (lock, devices, probe watcher, runs);
- ``errors``: the requests it refuses, each with its HTTP status;
- ``fixture``: what the probe watcher knows of the fixture;
- ``app.create_app(service)``: the FastAPI application (API, events, page);
- ``events.EventHub``: server-sent-event fan-out with a bounded queue per client;
- ``auth``: the bearer token and the bind check;
- ``static/``: the operator page (plain HTML/CSS/JS, no build step).
"""

from rig.daemon.app import create_app
from rig.daemon.service import StationService

__all__ = ["StationService", "create_app"]
