"""Separate hosts on one machine: each node of a session in a network namespace of its own (root only).

A rehearsal of the deployment where plant, controller and recorder run on three computers. `VirtualHosts` makes,
for the lifetime of a `with` block,

* a Linux bridge with an address of its own (the operator: the process that made the hosts, e.g. `ninode session`,
  which watches the graph and unpauses the plant from here);
* per host, a network namespace `ninode-<pid>-<host>` joined to the bridge by a veth pair, an address on a /24
  subnet no interface of this machine uses, loopback up;
* per process started through `command(host, argv)`, a private /dev/shm (a tmpfs in the process's own mount
  namespace), so Fast DDS cannot take its shared-memory shortcut between hosts: every byte crosses the veth links
  as UDP, as between computers.

Discovery needs no multicast (the bridge forwards none to the hosts, as on many real networks between machines):
every process gets the environment of README.md's "Across machines" section (`across_hosts_environment`):
ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, ROS_STATIC_PEERS = every host's address and the operator's, and the package's
Fast DDS profile (config/fastdds_across_hosts.xml: UDP sends that never block, no multicast discovery locator).

Bounded and self-stopping: `close()` (the end of the `with` block) deletes the namespaces, the veth pairs and the
bridge; hosts left behind by a process that was killed (its pid is gone) are deleted by the next `VirtualHosts`
made on the machine. `link_down(host)` / `link_up(host)` cut and restore one host's link (the host side of its
veth), to test what the loop does when the network fails. Nothing here imports rclpy.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import shutil
import subprocess

from ninode_ros.ros.env import across_hosts_environment

NAMESPACE_PREFIX = 'ninode-'
SUBNETS = ipaddress.ip_network('10.231.0.0/16')   # one /24 of it per VirtualHosts
MAX_HOSTS = 8
HOST_NAME = re.compile(r'[a-z][a-z0-9]{0,15}')
PRIVATE_SHM = 'mount -t tmpfs -o size=256m tmpfs /dev/shm && exec "$@"'


class VirtualHostsUnavailable(RuntimeError):
    """This machine cannot make network namespaces (not root, no `ip`, or the kernel refused); the message says
    which."""


def unavailable_reason() -> str | None:
    """Why VirtualHosts cannot run here (None when it can): root, iproute2's `ip` and network namespaces needed."""
    if os.geteuid() != 0:
        return f'network namespaces need root (this process runs as uid {os.geteuid()})'
    if shutil.which('ip') is None:
        return "iproute2's `ip` is not installed"
    if not os.path.exists('/proc/self/ns/net'):
        return 'this kernel has no network namespaces'
    return None


@dataclasses.dataclass(frozen=True)
class VirtualHost:
    name: str            # e.g. 'plant'
    namespace: str       # ninode-<pid>-<name>
    address: str         # its address on the bridge's subnet
    link: str            # the host side of its veth pair (in the operator's namespace)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=30)
    if check and result.returncode != 0:
        raise VirtualHostsUnavailable(f'`ip {" ".join(args)}` failed: {result.stderr.strip()[:300]}')
    return result


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def delete_stale_hosts() -> list[str]:
    """Delete the namespaces and bridges of VirtualHosts whose process has ended (killed before close()); returns
    the namespaces deleted."""
    deleted = []
    listed = _ip('netns', 'list', check=False).stdout.split()
    for name in listed:
        match = re.fullmatch(NAMESPACE_PREFIX + r'(\d+)-[a-z0-9]+', name)
        if match and not _pid_alive(int(match.group(1))):
            _ip('netns', 'delete', name, check=False)
            deleted.append(name)
    for line in _ip('-o', 'link', 'show', 'type', 'bridge', check=False).stdout.splitlines():
        match = re.search(r'\d+: (nn(\d+)br)[:@]', line)
        if match and not _pid_alive(int(match.group(2))):
            _ip('link', 'delete', match.group(1), check=False)
    return deleted


def _used_networks() -> list:
    networks = []
    for line in _ip('-o', '-4', 'addr', 'show', check=False).stdout.splitlines():
        match = re.search(r'inet (\S+)', line)
        if match:
            networks.append(ipaddress.ip_interface(match.group(1)).network)
    return networks


def free_subnet(pid: int):
    """A /24 of SUBNETS that overlaps no address of this machine's interfaces, the first from one derived from
    `pid`."""
    subnets = list(SUBNETS.subnets(new_prefix=24))
    used = _used_networks()
    for offset in range(len(subnets)):
        candidate = subnets[(pid + offset) % len(subnets)]
        if not any(candidate.overlaps(network) for network in used):
            return candidate
    raise VirtualHostsUnavailable(f'every /24 of {SUBNETS} is in use on this machine')


class VirtualHosts:
    """Hosts `names` (lower-case letters and digits, at most 16 characters, at most MAX_HOSTS of them) as network
    namespaces on a private bridge; see the module docstring. Use as a context manager."""

    def __init__(self, names, pid: int | None = None):
        names = list(names)
        if not 1 <= len(names) <= MAX_HOSTS or len(set(names)) != len(names):
            raise ValueError(f'host names {names}: 1..{MAX_HOSTS} distinct names needed')
        for name in names:
            if not HOST_NAME.fullmatch(name):
                raise ValueError(f'host name {name!r}: lower-case letters and digits, at most 16, letter first')
        self.pid = os.getpid() if pid is None else int(pid)
        self.names = names
        self.bridge = f'nn{self.pid}br'
        self.hosts: dict[str, VirtualHost] = {}
        self.operator_address: str | None = None
        self.created = False

    def __enter__(self) -> VirtualHosts:
        self.create()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def create(self) -> None:
        reason = unavailable_reason()
        if reason:
            raise VirtualHostsUnavailable(reason)
        delete_stale_hosts()
        subnet = free_subnet(self.pid)
        addresses = list(subnet.hosts())
        self.created = True
        try:
            _ip('link', 'add', self.bridge, 'type', 'bridge', 'mcast_snooping', '0')
            self.operator_address = str(addresses[-1])
            _ip('addr', 'add', f'{self.operator_address}/24', 'dev', self.bridge)
            _ip('link', 'set', self.bridge, 'up')
            for index, name in enumerate(self.names):
                host = VirtualHost(name, f'{NAMESPACE_PREFIX}{self.pid}-{name}', str(addresses[index]),
                                   f'nn{self.pid}h{index}')
                _ip('netns', 'add', host.namespace)
                self.hosts[name] = host
                _ip('link', 'add', host.link, 'type', 'veth', 'peer', 'name', 'eth0', 'netns', host.namespace)
                _ip('link', 'set', host.link, 'master', self.bridge, 'up')
                _ip('link', 'set', 'dev', host.link, 'type', 'bridge_slave', 'mcast_flood', 'off')   # no multicast
                _ip('-n', host.namespace, 'addr', 'add', f'{host.address}/24', 'dev', 'eth0')
                _ip('-n', host.namespace, 'link', 'set', 'eth0', 'up')
                _ip('-n', host.namespace, 'link', 'set', 'lo', 'up')
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Delete every namespace, veth pair and the bridge (idempotent). Processes still running in a namespace
        keep running, cut off from the others."""
        if not self.created:
            return
        for host in self.hosts.values():
            _ip('link', 'delete', host.link, check=False)
            _ip('netns', 'delete', host.namespace, check=False)
        _ip('link', 'delete', self.bridge, check=False)
        self.hosts = {}
        self.created = False

    @property
    def peers(self) -> list[str]:
        """Every address a process should list as a static peer: the hosts' and the operator's."""
        return [host.address for host in self.hosts.values()] + [self.operator_address]

    def environment(self, base: dict) -> dict:
        """`base` with the discovery settings of a process on any of these hosts or the operator
        (across_hosts_environment with every peer address)."""
        return across_hosts_environment(base, self.peers)

    def command_prefix(self, host: str) -> list[str]:
        """argv to put in front of a command to run it on `host` (its namespace, a private /dev/shm)."""
        return ['ip', 'netns', 'exec', self.hosts[host].namespace, 'sh', '-c', PRIVATE_SHM, 'sh']

    def link_down(self, host: str) -> None:
        """Cut `host` off the bridge (its link goes down; packets to and from it are lost)."""
        _ip('link', 'set', self.hosts[host].link, 'down')

    def link_up(self, host: str) -> None:
        _ip('link', 'set', self.hosts[host].link, 'up')
