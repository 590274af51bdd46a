"""The runner's side of the simulator-backed dVRK's bench: a fresh episode per trial, and its verdict.

``avsi-dvrk sim-server`` serves, under ``ros.sim_namespace`` (``<prefix>/avsi_sim``):

    reset     us -> bench   std_msgs/String, a token: make the bench ready for a new trial
    episode   bench -> us   std_msgs/String, latched JSON {episode, seed, request, sim_time}:
                            the answer to a reset (request = its token)
    verdict   bench -> us   std_msgs/String, latched JSON: the env's verdict of an episode

On a robot there is no such namespace (``sim_namespace: null``): a person readies
the bench and judges the trial. Nothing here commands an arm, so the safety layer
has nothing to check; the runner still waits, after a reset, for arm states
stamped after it (:meth:`SimBench.reset`'s ``sim_time``) before it reads any.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from typing import Any

from avsi_gym.dvrk.arm import ArmTimeout
from avsi_gym.dvrk.ros import Bus


class SimBench:
    """The bench topics under ``namespace``, on ``bus`` (the run's node)."""

    def __init__(self, bus: Bus, namespace: str, timeout_s: float = 5.0) -> None:
        self.namespace = namespace.rstrip("/")
        self._String = bus.message("std_msgs/String")
        self._cond = threading.Condition()
        self._episodes: list[dict[str, Any]] = []
        self._verdicts: list[dict[str, Any]] = []
        self._subs = [
            bus.subscribe(f"{self.namespace}/episode", "std_msgs/String", self._on(self._episodes), qos="latched", depth=10),
            bus.subscribe(f"{self.namespace}/verdict", "std_msgs/String", self._on(self._verdicts), qos="latched", depth=10),
        ]
        self._reset_pub = bus.publisher(f"{self.namespace}/reset", "std_msgs/String", qos="events", depth=10)
        self._pubs = [self._reset_pub]
        try:
            self._wait_for_server(timeout_s)
        except BaseException:
            self.close()
            raise

    def _on(self, into: list):
        def callback(msg) -> None:
            try:
                record = json.loads(msg.data)
            except ValueError:
                return  # not the bench's JSON: nothing to wait for in it
            with self._cond:
                into.append(record)
                self._cond.notify_all()

        return callback

    def _wait_for_server(self, timeout_s: float) -> None:
        """A message published before the server's subscriber is connected is lost: wait for it."""
        deadline = time.monotonic() + timeout_s
        while self._reset_pub.subscriber_count() == 0:
            if time.monotonic() > deadline:
                raise ArmTimeout(f"no sim-server listens on {self.namespace}/reset after {timeout_s:.1f} s (is it running? ros.sim_namespace right?)")
            time.sleep(0.02)

    def reset(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Ask for a fresh episode and return its record once the server answers (the env's
        reset takes a few seconds on a loaded machine)."""
        token = uuid.uuid4().hex
        self._reset_pub.publish(self._String(data=token))
        answer = self._wait(self._episodes, lambda r: r.get("request") == token, timeout_s)
        if answer is None:
            raise ArmTimeout(f"the sim-server did not answer the reset on {self.namespace}/reset within {timeout_s:.1f} s")
        return answer

    def verdict(self, episode: int, timeout_s: float) -> dict[str, Any] | None:
        """The verdict of ``episode``, or None if none comes within ``timeout_s``."""
        return self._wait(self._verdicts, lambda r: r.get("episode") == episode, timeout_s)

    def _wait(self, records: list, match, timeout_s: float) -> dict[str, Any] | None:
        with self._cond:
            found: list[dict[str, Any]] = []

            def seen() -> bool:
                found[:] = [r for r in records if match(r)]
                return bool(found)

            self._cond.wait_for(seen, timeout=timeout_s)
            return found[-1] if found else None

    def close(self) -> None:
        for handle in (*self._subs, *self._pubs):
            handle.close()
        self._subs, self._pubs = [], []


def open_bench(bus: Bus, namespace: str | None, timeout_s: float) -> SimBench | None:
    """The bench of a simulator's config, None for a robot's (``ros.sim_namespace: null``)."""
    return None if namespace is None else SimBench(bus, namespace, timeout_s)


FAILURE_MODES = {
    "D": "the dilation failed (the rim not grasped, not pulled far enough, or not held until the release)",
    "S": "the shunt is not enclosed in the vessel",
}
"""The env's (and the paper's Table I) failure modes."""


def verdict_line(summary: dict[str, Any], simulated: bool | None = None) -> str:
    """A run summary's verdict in words: the simulator's, or why there is none. ``simulated``
    (the run's config names a sim-server): default, whether the run got an episode."""
    if simulated is None:
        simulated = summary.get("episode") is not None
    verdict = summary.get("verdict")
    if verdict is not None:
        where = f"the simulator's, episode {verdict.get('episode')}, seed {verdict.get('seed')}, trial time {verdict.get('trial_time_s', float('nan')):.1f} s"
        if verdict.get("is_success"):
            return f"SUCCESS ({where})"
        mode = verdict.get("failure_mode")
        reason = (verdict.get("outcome") or {}).get("reason")
        why = f"; {reason}" if reason and reason != "evaluated" else ""  # "time limit", a simulator failure
        return f"FAILURE {mode}: {FAILURE_MODES.get(mode, 'unknown mode')} ({where}{why})"
    if summary.get("dry_run"):
        return "none: a dry run moves nothing"
    if not simulated:
        return "judge it on the bench: success is the shunt inside the vessel with both jaws released; " + "; ".join(f"{m}: {t}" for m, t in FAILURE_MODES.items())  # fmt: skip
    if summary["status"] in ("completed", "time_limit"):
        return "none received from the simulator (is the sim-server still running?)"
    return f"none: the run ended early ({summary['status']}); the simulator judges the episode at its time limit, with the arms held"
