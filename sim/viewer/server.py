"""Starting the viser server: the port is checked first (viser would silently move on)."""

from __future__ import annotations

import contextlib
import errno
import socket
import sys

import viser


class PortInUseError(RuntimeError):
    """The requested port cannot be bound."""


def check_port(host: str, port: int) -> None:
    """Raises :class:`PortInUseError` (one line) unless ``host:port`` can be bound now.

    The host is resolved and bound for every port, ``port = 0`` (any free port) included,
    so an unknown host or an address of another machine is a ``ValueError`` naming the
    host (viser would retry ports forever). The probe binds with ``SO_REUSEADDR``, as the
    server will, so lingering closed connections do not count.
    """
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"--port must be an integer in 0..65535, got {port!r}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise ValueError(f"--host {host!r} cannot be resolved ({err.strerror})") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as err:
            if err.errno == errno.EADDRNOTAVAIL:
                raise ValueError(f"--host {host!r} is not an address of this machine ({err.strerror}); "
                                 f"use 127.0.0.1, 0.0.0.0 or one of its own addresses") from None
            raise PortInUseError(f"port {port} on {host} is in use ({err.strerror}); "
                                 f"stop the other server or pick another with --port") from None


def start_server(host: str, port: int, label: str, verbose: bool = True) -> viser.ViserServer:
    """A viser server on exactly ``host:port`` (checked), up direction +z.

    viser's banner goes to stderr, so stdout stays for results (``--measure-seconds``).
    """
    check_port(host, port)
    with contextlib.redirect_stdout(sys.stderr):
        server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
    if port and server.get_port() != port:
        stop_server(server)
        raise PortInUseError(f"port {port} on {host} was taken while starting; pick another with --port")
    server.scene.set_up_direction("+z")
    return server


def stop_server(server: viser.ViserServer) -> None:
    """Stops ``server`` (its goodbye line to stderr too)."""
    with contextlib.redirect_stdout(sys.stderr):
        server.stop()


def url(server: viser.ViserServer) -> str:
    """The address to open: a wildcard host shows as loopback (``0.0.0.0`` as 127.0.0.1,
    ``::`` as ``[::1]``), an IPv6 literal in brackets with its zone's ``%`` escaped
    (RFC 3986, RFC 6874)."""
    host = server.get_host()
    shown = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(host, host)
    if ":" in shown:
        shown = "[" + shown.replace("%", "%25") + "]"
    return f"http://{shown}:{server.get_port()}"
