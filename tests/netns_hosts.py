"""Hosts made with network namespaces and veth pairs: one router host, every other host joined to it by a
veth pair on a private /30 subnet (10.231.<i>.1 on the router's side, 10.231.<i>.2 on the host's).

Processes run in a host with `ip netns exec`; a host's link is cut with `ip link set DEV down` inside its
namespace. Needs root and iproute2 (`NETNS_OK` says whether they are there).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

from conftest import popen, stop_groups

NETNS_OK = os.geteuid() == 0 and shutil.which("ip") is not None
NETNS_WHY = "network namespaces need root and iproute2 (CI runs as root)"


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True)


class Hosts:
    """`hosts` maps a host name to its subnet index (1..254); the router host is always there."""

    def __init__(self, tag: str, hosts: Mapping[str, int], subnet: int = 231) -> None:
        self.tag, self.hosts, self.subnet = tag, dict(hosts), subnet
        self.ns = {h: f"mcps{tag}{h}" for h in ["router", *self.hosts]}
        try:
            for ns in self.ns.values():
                sh("ip", "netns", "add", ns)
                sh("ip", "-n", ns, "link", "set", "lo", "up")
            for h, i in self.hosts.items():
                a, b = f"v{tag}r{i}", f"v{tag}h{i}"
                sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
                sh("ip", "link", "set", a, "netns", self.ns["router"])
                sh("ip", "link", "set", b, "netns", self.ns[h])
                sh("ip", "-n", self.ns["router"], "addr", "add", f"10.{subnet}.{i}.1/30", "dev", a)
                sh("ip", "-n", self.ns[h], "addr", "add", f"10.{subnet}.{i}.2/30", "dev", b)
                sh("ip", "-n", self.ns["router"], "link", "set", a, "up")
                sh("ip", "-n", self.ns[h], "link", "set", b, "up")
        except BaseException:
            self.close()
            raise

    def link(self, host: str, up: bool) -> None:
        sh("ip", "-n", self.ns[host], "link", "set", f"v{self.tag}h{self.hosts[host]}", "up" if up else "down")

    def router_ip(self, host: str) -> str:
        """The router's address as `host` reaches it."""
        return f"10.{self.subnet}.{self.hosts[host]}.1"

    def router_endpoint(self, host: str, proto: str = "tcp") -> str:
        return f"{proto}/{self.router_ip(host)}:7447"

    def exec_prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host]]

    def close(self) -> None:
        for ns in self.ns.values():  # deleting a namespace deletes its ends of the veth pairs
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


class NsProcs:
    """`python -m mcps ...` processes in the hosts, each logging to TMP/<name>.log, stopped with SIGINT."""

    def __init__(self, hosts: Hosts, tmp: Path) -> None:
        self.hosts, self.tmp = hosts, tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, host: str, *args: str, net: list[str] | None = None) -> subprocess.Popen:
        """Start `mcps ARGS` in `host`: the router host listens on tcp/0.0.0.0:7447, any other host is a
        client of it; `net` replaces those network options."""
        if net is None:
            net = ["--listen", "tcp/0.0.0.0:7447"] if host == "router" else \
                ["--mode", "client", "--connect", self.hosts.router_endpoint(host)]
        with open(self.tmp / f"{name}.log", "ab") as log:
            p = popen([*self.hosts.exec_prefix(host), sys.executable, "-m", "mcps", *args, *net],
                      stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                      env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        stop_groups(self.procs.values())
