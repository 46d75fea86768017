"""Starting the viser server the viewer draws on: bound where it is told, the share button
off (it reaches the internet) and lit without shadows or an environment map."""

from __future__ import annotations

import contextlib
import io

import viser

from tissue_app.viewer.pinned import guard_message_events


def create_server(
    host: str = "127.0.0.1",
    port: int = 8080,
    *,
    label: str | None = "Heart soft tissue",
    verbose: bool = False,
) -> viser.ViserServer:
    """Start a viser server bound to ``host`` (default 127.0.0.1), share button off.

    viser silently moves to port + 1 (+2, ...) when ``port`` is busy: read the
    real one with ``server.get_port()`` (or :func:`server_url`).
    ``verbose=False`` also swallows viser's start-up URL panel (printed to
    stdout during construction, whatever its own ``verbose`` says).
    """
    quiet = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
    with quiet:
        server = viser.ViserServer(host=host, port=int(port), label=label, verbose=verbose)
    guard_message_events(server)  # our threads push messages: viser's wake-up is not thread-safe
    # The share button reaches the internet; the viewer works offline.
    server.gui.configure_theme(show_share_button=False, dark_mode=False)
    configure_lighting(server)
    return server


#: Ambient light that stands in for viser's default environment map (its mean brightness
#: on the tissue: measured on the default scene's front view, see docs/decisions/viewer.md).
ENV_FILL_INTENSITY = 0.6


def configure_lighting(server: viser.ViserServer) -> None:
    """viser's default lights without shadows and without its environment map.

    Nothing in the scene casts a shadow (every mesh is added with ``cast_shadow=False``),
    so the default key light's three shadow cascades only cost render passes and shader
    size. The default environment map (an HDRI turned into a PMREM cube and sampled per
    pixel by every standard material) costs seconds in a software-WebGL browser (headless
    screenshots: the page's first textured frame came 9.6 s after load with it, 3.3 s
    without) and a few ms per frame on a GPU; an ambient light of the same mean
    brightness on the tissue replaces it (the texture is matte: no reflections are lost
    that a viewer would see).
    """
    server.scene.configure_default_lights(enabled=True, cast_shadow=False)
    server.scene.configure_environment_map(hdri=None)
    server.scene.add_light_ambient("/lights/environment", intensity=ENV_FILL_INTENSITY)


def server_url(server: viser.ViserServer, host: str | None = None) -> str:
    """``http://HOST:PORT/`` of a running server, with the real (possibly shifted) port.

    A server bound to 0.0.0.0 is reported as 127.0.0.1 (reachable locally).
    """
    h = host or server.get_host()
    if h in ("0.0.0.0", "::", ""):
        h = "127.0.0.1"
    return f"http://{h}:{server.get_port()}/"
