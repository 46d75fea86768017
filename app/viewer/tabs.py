"""Private mode's tabs: each browser tab that connects gets its browser's session back or a new
one (:meth:`SessionManager.attach <tissue_app.runtime.sessions.SessionManager.attach>`), a notice
when there is no room, and a modal when its session ends (with a button for a new one)."""

from __future__ import annotations

import logging

from tissue_app.runtime.loop import SimulationStopped
from tissue_app.runtime.sessions import ClientLimitError, SessionLimitError
from tissue_app.viewer.view import ClientTarget

log = logging.getLogger("tissue.server")

FULL_NOTICE = "## {title}\n\n{why}. Close another tab, or try again in a few minutes."


def show_full_notice(client, exc: Exception) -> None:
    """Tell a tab that gets no tissue why (a modal, not a hang): the class is full, or this
    computer runs its share already."""
    why = str(exc)
    title = "This computer has its share of tissues" if isinstance(exc, ClientLimitError) \
        else "The class is full"
    text = FULL_NOTICE.format(title=title, why=why[:1].upper() + why[1:])
    try:
        client.gui.add_markdown(text)
        with client.gui.add_modal("No tissue"):
            client.gui.add_markdown(text)
    except Exception:  # noqa: BLE001 - the tab left meanwhile
        log.debug("could not show the full notice to client %s", client.client_id)


class Tabs:
    """The tabs of one viser server (``viser``) and the process's sessions (``sessions``, a
    SessionManager, set once it exists). ``identify(client_id) -> (owner, address)``: who
    opened the tab (the gateway vouches for it). ``connect`` / ``disconnect``: viser's client
    hooks (its thread pool); ``notify``: the SessionManager's tab notice."""

    def __init__(self, viser, identify, sessions=None) -> None:
        self.viser = viser
        self.identify = identify
        self.sessions = sessions

    def connect(self, client) -> None:
        """Private mode, viser's thread pool: a new tab gets its browser's session back or a
        new one (building it takes up to ~1 s), or a notice when there is no room."""
        if client.client_id not in self.viser.get_clients():
            return  # gone already
        owner, address = self.identify(client.client_id)
        try:
            self.sessions.attach(ClientTarget(client), client.client_id, owner=owner,
                                 client=address)
        except SessionLimitError as exc:
            show_full_notice(client, exc)
            return
        except SimulationStopped as exc:  # it ended while its view was built, or the server stops
            self.lost(client.client_id, str(exc))
            return
        if client.client_id not in self.viser.get_clients():
            self.sessions.detach(client.client_id)  # left while its session was built

    def lost(self, client_id: int, text: str) -> None:
        """The session a tab was opening ended meanwhile (ended by its owner or the lecturer,
        or the server is stopping): the tab is told ``text`` (why) and offered a new one."""
        self.notify(client_id, text, ended=True)

    def notify(self, client_id: int, text: str, ended: bool) -> None:
        """Tell tab ``client_id`` about its session in a modal; ``ended``: the session it
        showed is gone, so its panel is cleared and a button starts a new one."""
        client = self.viser.get_clients().get(client_id)
        if client is None:
            return
        if ended:
            client.gui.reset()
        with client.gui.add_modal("Your session ended" if ended else "A new session") as modal:
            client.gui.add_markdown(text)
            button = client.gui.add_button("Start a new tissue" if ended else "OK")

        @button.on_click
        def _(_event) -> None:
            modal.close()
            if ended:
                self.connect(client)

    def disconnect(self, client) -> None:
        self.sessions.detach(client.client_id)

