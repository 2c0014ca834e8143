"""The Ray executor's own local instance: it listens on loopback only and does not outlive its driver.

Each test runs a real driver process whose one Ray task holds until released, and looks at the
processes of that driver's Ray instance in /proc: the driver and everything descended from it.
"""

from __future__ import annotations

import ipaddress
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

# The driver: a Ray study of one task, which holds its worker until the file "release" appears.
# ``hold`` is defined in __main__, so Ray ships it by value and its workers need not import this file.
DRIVER = """
import sys
import time
from pathlib import Path

from morphcomp.studies.executors import RayExecutor
from morphcomp.studies.workers import BatchOutcome, BatchJob
from morphcomp.studies.spec import RunPlan

flags = Path(sys.argv[1])


def hold(batch):
    (flags / "running").touch()
    while not (flags / "release").exists():
        time.sleep(0.05)
    return BatchOutcome(batch.run_key, ())


run = RunPlan(run_key="held", grid=[[3]], task="Walker-v0", algo="ppo", preset="sane", hidden=(8,),
              timesteps=1, seed=0)
batch = BatchJob(run_key="held", backend="evogym", runs=(run,))
RayExecutor(workers=1, worker=hold).run([batch], on_start=lambda _: None, on_outcome=lambda _: None)
"""

Address = ipaddress.IPv4Address | ipaddress.IPv6Address


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent PID, start time) of a process; None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    return fields[0], int(fields[1]), int(fields[19])


def _command(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


def _tree(root: int) -> dict[int, int]:
    """``root`` and its live descendants: PID -> start time (which tells a reused PID)."""
    stats = {int(p): s for p in os.listdir("/proc") if p.isdigit() and (s := _stat(int(p)))}
    tree, frontier = {}, [root]
    while frontier:
        pid = frontier.pop()
        tree[pid] = stats[pid][2]
        frontier += [child for child, (_, parent, _) in stats.items() if parent == pid]
    return tree


def _survivors(processes: dict[int, int]) -> dict[int, str]:
    """Those of ``processes`` still running (zombies have ended): PID -> command line."""
    return {
        pid: _command(pid)
        for pid, start in processes.items()
        if (stat := _stat(pid)) and stat[2] == start and stat[0] != "Z"
    }


def _survivors_after(processes: dict[int, int], timeout: float) -> dict[int, str]:
    """Waits up to ``timeout`` seconds for ``processes`` to end; returns those still running."""
    deadline = time.monotonic() + timeout
    while (left := _survivors(processes)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def _address(hexadecimal: str) -> Address:
    """An address as /proc/net/tcp{,6} writes it: 32-bit words in host (little-endian) order."""
    raw = bytes.fromhex(hexadecimal)
    return ipaddress.ip_address(b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4)))


def _is_loopback(address: Address) -> bool:
    mapped = address.ipv4_mapped if isinstance(address, ipaddress.IPv6Address) else None
    return (mapped or address).is_loopback


def _listening(pids: dict[int, int]) -> list[tuple[Address, int, str]]:
    """The (address, port, command line) of every TCP socket that ``pids`` listen on and every UDP
    socket they have bound without connecting it."""
    owners = {}
    for pid in pids:
        for fd in os.scandir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(fd.path)
            except OSError:  # closed meanwhile
                continue
            if target.startswith("socket:["):
                owners[target.removeprefix("socket:[").rstrip("]")] = _command(pid)
    found = []
    for table, state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):  # LISTEN, unconnected
        path = Path("/proc/net") / table
        for line in path.read_text().splitlines()[1:] if path.exists() else []:
            fields = line.split()
            if fields[3] == state and fields[9] in owners:
                host, port = fields[1].split(":")
                found.append((_address(host), int(port, 16), owners[fields[9]]))
    return found


@pytest.fixture
def held_driver(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], dict[int, int]]]:
    """A driver whose Ray task is running, and the processes of its Ray instance, driver included;
    whatever of them a failed test leaves is killed."""
    with open(tmp_path / "driver.log", "wb") as log:
        driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path)], stdout=log, stderr=log)
    processes: dict[int, int] = {}
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "running").exists():
            assert driver.poll() is None, (tmp_path / "driver.log").read_text()
            assert time.monotonic() < deadline, "the Ray task never started"
            time.sleep(0.1)
        processes = _tree(driver.pid)
        yield driver, processes
    finally:
        driver.kill()
        driver.wait()
        for pid in _survivors(processes):
            os.kill(pid, signal.SIGKILL)


def test_the_local_instance_listens_on_loopback_only_and_stops_with_its_study(tmp_path, held_driver) -> None:
    driver, processes = held_driver
    listening = _listening(processes)
    servers = {Path(command.split()[0]).name for _, _, command in listening}
    assert {"gcs_server", "raylet"} <= servers, listening
    assert [entry for entry in listening if not _is_loopback(entry[0])] == []

    (tmp_path / "release").touch()
    assert driver.wait(timeout=60) == 0, (tmp_path / "driver.log").read_text()
    assert _survivors_after(processes, timeout=10) == {}


def test_a_killed_driver_leaves_no_process_of_its_instance(held_driver) -> None:
    driver, processes = held_driver
    commands = {_command(pid) for pid in processes}
    # The agents are what outlived a killed driver before; gcs_server and raylet die with it anyway.
    assert {"ray::DashboardAgent", "ray::RuntimeEnvAgent"} <= commands, commands

    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    assert _survivors_after(processes, timeout=20) == {}
