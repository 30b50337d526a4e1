"""The ground station's side of the lockstep clock (docs/network.md, time): what each tick is
owed on the links it reads by count (its own MAVLink link to each vehicle, the ADS-B port, the
fleet's keys it hears) and what it sent its vehicles over MAVLink meanwhile."""

from __future__ import annotations

from typing import Callable

from fleetlink.lockstep import Owed, SentSince, arrivals, on_key, to_port, to_vehicle

from .traffic import TrafficReceiver


class TrafficOwed(Owed):
    """The obstacle's ADS-B reports owed to the ground station: counted from the port they come
    from (named in the grant), so a spoofer's are read and judged, never taken for them."""

    def __init__(self, receiver: TrafficReceiver):
        self.receiver = receiver
        self.port = receiver.sock.getsockname()[1]
        super().__init__(to_port("adsb", self.port), receiver.take)

    def settle(self, counts: dict, deadline_s: float, k: int | None = None) -> None:
        for channel in counts:
            src, sep, dst = channel.partition(">")
            if sep and src.startswith("adsb") and src[4:].isdigit() and dst == str(self.port):
                self.channel, self.receiver.counted_source = channel, int(src[4:])
        super().settle(counts, deadline_s, k)


class StationLockstep:
    """Hooks the station into its ``LockstepClock``: ``idle`` while the clock waits (the epoch
    announced, for a process that starts or restarts; its vehicle links polled before the start),
    the links built and emptied in the start-up's DRAIN tick, what it sent counted before each
    report; ``settle(k)`` before each step."""

    def __init__(self, clock, vehicles, sensor, inboxes: list, announce: Callable[[], None]):
        self.clock, self.vehicles, self.sensor, self.inboxes = clock, vehicles, sensor, inboxes
        self.announce = announce
        self.links: list | None = None
        self._sent = SentSince()
        self._mark_sent()  # what was sent before the mission is not counted
        clock.idle, clock.on_drain, clock.before_report = self._idle, self._drain, self._count_sent

    def _idle(self) -> None:
        self.announce()
        if self.vehicles is not None and self.links is None:
            self.vehicles.poll()

    def _mark_sent(self) -> None:
        if self.vehicles is not None:
            for vid, peer in self.vehicles.peers.items():
                self._sent.add(self.clock.sent, None, vid, peer.sent)

    def _drain(self) -> None:
        self.links = self._build()
        for link in self.links:
            link.drain()
        self._mark_sent()  # counting starts now

    def _build(self) -> list:
        """The vehicles' GCS links and the ADS-B port, read by count only from here on."""
        links = []
        if self.vehicles is not None:
            for vid, peer in self.vehicles.peers.items():
                addr, sysid = peer.local_address, self.vehicles.sysid.get(vid)
                if addr is not None and sysid is not None:
                    links.append(Owed(to_port(f"mav{sysid}", addr[1]), lambda n, vid=vid: self.vehicles.take(vid, n)))
            self.vehicles.gate(self.clock.now_s)
        if isinstance(self.sensor, TrafficReceiver):
            self.sensor.gated = True
            links.append(TrafficOwed(self.sensor))
        elif self.sensor is not None:
            links.append(arrivals(on_key(self.sensor.key), self.sensor.arrived))
        for inbox in self.inboxes:  # what the fleet published on the keys it hears
            links += [arrivals(on_key(key), lambda key=key, ib=inbox: ib.arrived(key)) for key in inbox.subscribed_keys()]
        return links

    def _count_sent(self) -> None:
        if self.vehicles is not None:
            for vid, peer in self.vehicles.peers.items():
                sysid, addr = self.vehicles.sysid.get(vid), peer.local_address
                known = sysid is not None and addr is not None
                self._sent.add(self.clock.sent, to_vehicle(sysid, "gcs", addr[1]) if known else None, vid, peer.sent)

    def settle(self, k: int) -> None:
        self.clock.settle(self.links or [], k)
