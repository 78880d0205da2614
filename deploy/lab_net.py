"""Emulated hosts for `sweepteam lab`: Linux network namespaces, veth links and a bridge.

One run's network, all under a prefix of its own (`swl` + 6 hex digits, so that parallel runs
and the cleanup of a dead run's leftovers never touch another's):

- ``PREFIX-sw``: a namespace holding the bridge ``br0`` (the switch), so that nothing of the
  lab is bridged or filtered by this machine's own namespace;
- ``PREFIX-h1`` .. ``PREFIX-hN``: one namespace per host, with ``lo`` and ``eth0`` at
  ``10.213.X.k/24``; the other end of ``eth0`` is port ``hk`` of the bridge;
- ``PREFIX-c``: the one link in this namespace, at ``10.213.X.254/24``, the bridge's port
  ``ctl`` at its other end: the launcher reaches the routers through it.

X is picked so that 10.213.X.0/24 overlaps no address or route this namespace has (under a lock,
so two runs never pick the same). No existing interface is changed. A partition takes a host's
bridge port down (``ip link set hk down``) and a heal brings it up. `down` stops whatever still
runs in the lab's namespaces (by pid, from ``ip netns pids``), then deletes the link and the
namespaces, which takes their veths with them. A state file per run (owner pid and start time)
lets a later run remove what a killed run left behind.
"""

from __future__ import annotations

import contextlib
import fcntl
import ipaddress
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from deploy.errors import ConfigError

__all__ = [
    "LabError",
    "LabNetwork",
    "capability",
    "clean_leftovers",
    "host_name",
    "lab_network",
]

PREFIX = "swl"
SUBNET_BASE = "10.213"
CONTROL_OCTET = 254
MAX_HOSTS = 32
IP_TIMEOUT_S = 10.0


class LabError(ConfigError):
    """The lab's network cannot be made or used here; the message is one line (exit 2)."""


def state_dir() -> Path:
    base = Path("/run") if Path("/run").is_dir() and os.access("/run", os.W_OK) else None
    return (base or Path(tempfile.gettempdir())) / "sweepteam-lab"


def host_name(k: int) -> str:
    return f"host{k}"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    try:
        done = subprocess.run(
            ["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        raise LabError(f"ip {' '.join(args)}: {err}") from None
    if check and done.returncode != 0:
        detail = (done.stderr or done.stdout).strip().splitlines()
        raise LabError(f"ip {' '.join(args)}: {detail[0] if detail else done.returncode}")
    return done


def capability() -> str | None:
    """Why a lab cannot run here (one line), or None: root, `ip`, and a namespace with a
    bridge and a veth pair in it, made and removed."""
    if not sys.platform.startswith("linux"):
        return "lab needs Linux network namespaces"
    if os.geteuid() != 0:
        return "lab needs root (it makes network namespaces and links)"
    if shutil.which("ip") is None:
        return "lab needs the ip command (iproute2)"
    probe = f"{PREFIX}{uuid.uuid4().hex[:6]}-probe"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "add", "name", "br0", "type", "bridge")
        _ip("-n", probe, "link", "add", "name", "pa", "type", "veth", "peer", "name", "pb")
    except LabError as err:
        return f"lab cannot make network namespaces here: {err}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


def _start_time(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _used_networks() -> list[ipaddress.IPv4Network]:
    nets = []
    for args in (("-4", "-o", "addr", "show"), ("-4", "route", "show", "table", "all")):
        for line in _ip(*args).stdout.splitlines():
            for word in line.split():
                with contextlib.suppress(ValueError):
                    if "/" in word or word[:1].isdigit():
                        nets.append(ipaddress.ip_network(word, strict=False))
    return [n for n in nets if isinstance(n, ipaddress.IPv4Network)]


@dataclass(slots=True)
class LabNetwork:
    """The network of one lab run (module docstring); `up` makes it, `down` removes it."""

    hosts: int
    prefix: str = field(default_factory=lambda: f"{PREFIX}{uuid.uuid4().hex[:6]}")
    octet: int | None = None  # the X of 10.213.X.0/24, picked by `up`
    partitioned: set[int] = field(default_factory=set)
    made: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.hosts <= MAX_HOSTS:
            raise LabError(f"--hosts must be 1 to {MAX_HOSTS}, not {self.hosts}")

    # -- names ------------------------------------------------------------------------------

    @property
    def switch(self) -> str:
        return f"{self.prefix}-sw"

    @property
    def control_link(self) -> str:
        return f"{self.prefix}-c"

    def netns(self, k: int) -> str:
        return f"{self.prefix}-h{k}"

    def address(self, k: int) -> str:
        """Host k's address (k = 1..hosts), or the control link's (k = CONTROL_OCTET)."""
        if self.octet is None:
            raise LabError("the lab's network is not up")
        return f"{SUBNET_BASE}.{self.octet}.{k}"

    @property
    def subnet(self) -> str:
        return f"{SUBNET_BASE}.{self.octet}.0/24"

    def exec_prefix(self, k: int) -> list[str]:
        """The argv prefix that runs a command on host k."""
        return ["ip", "netns", "exec", self.netns(k)]

    def namespaces(self) -> list[str]:
        return [*(self.netns(k) for k in range(1, self.hosts + 1)), self.switch]

    def describe(self) -> dict:
        return {
            "prefix": self.prefix,
            "subnet": self.subnet if self.octet is not None else None,
            "bridge": f"br0 in {self.switch}",
            "control_link": {"name": self.control_link, "address": self.address(CONTROL_OCTET)}
            if self.octet is not None
            else None,
            "hosts": [
                {"host": host_name(k), "netns": self.netns(k), "address": self.address(k)}
                for k in range(1, self.hosts + 1)
            ]
            if self.octet is not None
            else [],
        }

    # -- life -------------------------------------------------------------------------------

    def up(self) -> LabNetwork:
        """Make the namespaces, the bridge and the links; on any failure remove what was made
        and raise LabError."""
        directory = state_dir()
        directory.mkdir(parents=True, exist_ok=True)
        try:
            with (directory / "lock").open("a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # picking X and claiming it is one step
                self.octet = self._free_octet()
                self._write_state()
                self.made = True
                _ip("netns", "add", self.switch)
                _ip(
                    *("link", "add", "name", self.control_link, "type", "veth"),
                    *("peer", "name", "ctl", "netns", self.switch),
                )
                _ip("addr", "add", f"{self.address(CONTROL_OCTET)}/24", "dev", self.control_link)
            sw = ("-n", self.switch)
            _ip(*sw, "link", "add", "name", "br0", "type", "bridge")
            _ip(*sw, "link", "set", "br0", "up")
            _ip(*sw, "link", "set", "ctl", "master", "br0", "up")
            _ip("link", "set", self.control_link, "up")
            for k in range(1, self.hosts + 1):
                ns = self.netns(k)
                _ip("netns", "add", ns)
                veth = ("name", f"h{k}", "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip(*sw, "link", "add", *veth)
                _ip(*sw, "link", "set", f"h{k}", "master", "br0", "up")
                _ip("-n", ns, "addr", "add", f"{self.address(k)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.down()
            raise
        return self

    def _free_octet(self) -> int:
        used = _used_networks()
        start = int(self.prefix[len(PREFIX) :], 16) % 200 + 20
        for i in range(256):
            octet = (start + i) % 256
            net = ipaddress.ip_network(f"{SUBNET_BASE}.{octet}.0/24")
            if not any(net.overlaps(u) for u in used if u.prefixlen > 0):
                return octet
        raise LabError(f"no free /24 in {SUBNET_BASE}.0.0/16 on this machine")

    def _state_path(self) -> Path:
        return state_dir() / f"{self.prefix}.json"

    def _write_state(self) -> None:
        doc = {
            "prefix": self.prefix,
            "hosts": self.hosts,
            "octet": self.octet,
            "owner_pid": os.getpid(),
            "owner_start": _start_time(os.getpid()),
        }
        self._state_path().write_text(json.dumps(doc) + "\n")

    def stop_processes(self) -> list[int]:
        """SIGKILL whatever still runs in the lab's namespaces (only our own processes can be
        there); the pids."""
        killed = []
        for ns in self.namespaces():
            done = _ip("netns", "pids", ns, check=False)
            for word in done.stdout.split():
                if word.isdigit() and int(word) != os.getpid():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(int(word), signal.SIGKILL)
                        killed.append(int(word))
        return killed

    def down(self) -> list[str]:
        """Remove everything `up` made (idempotent; what is already gone is skipped); the
        problems met, one line each (empty when all is removed)."""
        if not self.made:
            return []
        problems: list[str] = []
        self.stop_processes()
        names = set(_ip("netns", "list", check=False).stdout.split())
        links = _ip("-o", "link", "show", check=False).stdout
        if f" {self.control_link}@" in links or f" {self.control_link}:" in links:
            done = _ip("link", "del", self.control_link, check=False)
            if done.returncode != 0:
                problems.append(f"link {self.control_link}: {done.stderr.strip()}")
        for ns in self.namespaces():
            if ns in names:
                done = _ip("netns", "del", ns, check=False)
                if done.returncode != 0:
                    problems.append(f"netns {ns}: {done.stderr.strip()}")
        with contextlib.suppress(FileNotFoundError):
            self._state_path().unlink()
        self.made = False
        self.partitioned.clear()
        return problems

    # -- faults -----------------------------------------------------------------------------

    def _host(self, k: int) -> int:
        if not 1 <= k <= self.hosts:
            raise LabError(f"no host{k} in a lab of {self.hosts} hosts")
        return k

    def partition(self, k: int) -> None:
        """Cut host k off: its bridge port down (its own processes still reach each other)."""
        _ip("-n", self.switch, "link", "set", f"h{self._host(k)}", "down")
        self.partitioned.add(k)

    def heal(self, k: int) -> None:
        _ip("-n", self.switch, "link", "set", f"h{self._host(k)}", "up")
        self.partitioned.discard(k)


def clean_leftovers() -> list[str]:
    """Remove the networks of lab runs whose owner is gone (killed before its cleanup); the
    prefixes removed. Another run's network, whose owner lives, is left alone."""
    directory = state_dir()
    removed = []
    for path in sorted(directory.glob(f"{PREFIX}*.json")):
        try:
            doc = json.loads(path.read_text())
            pid, start = int(doc["owner_pid"]), doc.get("owner_start")
            net = LabNetwork(int(doc["hosts"]), prefix=str(doc["prefix"]), octet=doc["octet"])
        except (OSError, ValueError, KeyError, TypeError, LabError):
            continue
        if _start_time(pid) is not None and _start_time(pid) == start:
            continue  # its owner still runs
        net.made = True
        net.down()
        removed.append(net.prefix)
    return removed


@contextmanager
def lab_network(hosts: int) -> Iterator[LabNetwork]:
    """A lab network of `hosts` for the block: LabError (one line) if this machine cannot have
    one; removed on the way out whatever happened, with Ctrl-C and SIGTERM held off meanwhile."""
    reason = capability()
    if reason is not None:
        raise LabError(reason)
    for prefix in clean_leftovers():
        print(f"lab: removed what a killed run left ({prefix}-*)", file=sys.stderr)
    net = LabNetwork(hosts)
    try:
        net.up()
        yield net
    finally:
        held = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            problems = net.down()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        for problem in problems:
            print(f"lab: could not remove {problem}", file=sys.stderr)
