"""Class mode's tabs (``tissue serve --mode class``): the lecturer's tabs drive the lecturer's
session; a student's tab watches it read-only (no session of its own: one computed frame for
the room) until the student presses "Take my own tissue", which gives the tab a session of
its own copied from the lecturer's tissue at that moment (:mod:`tissue_app.runtime.classroom`).
A reloaded student tab gets its own session back."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from tissue_app.runtime.loop import SimulationStopped
from tissue_app.runtime.sessions import SessionLimitError
from tissue_app.viewer.tabs import Tabs, show_full_notice
from tissue_app.viewer.view import ClientTarget

log = logging.getLogger("tissue.server")

FORK_BUTTON = "Take my own tissue"
WATCH_TEXT = ("**Watching the lecturer's tissue** (live; the controls follow the lecturer). "
              f"Press *{FORK_BUTTON}* for a copy of it that you drag and change yourself.")


class ClassTabs(Tabs):
    """Tabs of a class-mode server. ``role(client_id)``: "admin" (the lecturer) or "user";
    ``classroom``: the :class:`~tissue_app.runtime.classroom.Classroom`; ``show(target,
    session, readonly)``: the view of a session on a tab."""

    def __init__(self, viser, identify, role: Callable[[int], str | None], classroom,
                 show: Callable[[Any, Any, bool], Any]) -> None:
        super().__init__(viser, identify, classroom.sessions)
        self.role = role
        self.classroom = classroom
        self.show = show
        self._forking: set[int] = set()
        self._lock = threading.Lock()

    def connect(self, client) -> None:
        """viser's thread pool: the lecturer's tab shows the lecturer's session; a student's
        tab its browser's own session when one waits for it (a reload), else watches."""
        cid = client.client_id
        if cid not in self.viser.get_clients():
            return  # gone already
        owner, _address = self.identify(cid)
        m = self.sessions
        lecturer = self.role(cid) == "admin"
        own = None if lecturer else m.own_tab_session(owner)
        entry = m.default if own is None else own
        readonly = own is None and not lecturer
        if own is None and not self.classroom.tab_joined(cid, lecturer=lecturer):
            show_full_notice(client, SessionLimitError(
                f"the class is full: {self.classroom.max_watchers} students watch already"))
            return
        if readonly:
            self._watch_panel(client)
        try:
            m.watch(entry, cid, lambda: self.show(ClientTarget(client), entry, readonly))
        except SimulationStopped as exc:  # its own session ended meanwhile, or the server stops
            self.classroom.tab_left(cid)
            self.lost(cid, str(exc))
            return
        if cid not in self.viser.get_clients():
            self.disconnect(client)  # left while its view was built

    def _watch_panel(self, client) -> None:
        client.gui.add_markdown(WATCH_TEXT)
        button = client.gui.add_button(FORK_BUTTON, color="green",
                                       hint="a session of your own, starting from the "
                                       "lecturer's tissue as it is now")

        @button.on_click
        def _(_event) -> None:
            self.fork(client)

    def fork(self, client) -> None:
        """The student's tab gets a session of its own, a copy of the lecturer's tissue now
        (building it reads the lecturer's state through its simulation thread); a full
        class leaves the tab watching, with a notice."""
        cid = client.client_id
        with self._lock:
            if cid in self._forking or self.role(cid) != "user":
                return
            self._forking.add(cid)
        try:
            owner, address = self.identify(cid)
            try:
                entry = self.sessions.create(origin="tab", owner=owner, client=address)
            except SessionLimitError as exc:
                show_full_notice(client, exc)
                return
            except SimulationStopped:
                return  # the server is stopping: the tab is about to lose its connection
            self.sessions.detach(cid)  # the watching view stops
            self.classroom.tab_left(cid)
            if cid not in self.viser.get_clients():
                return  # left meanwhile: the session waits for its reload (or idles out)
            client.gui.reset()
            try:
                self.sessions.watch(entry, cid, lambda: self.show(ClientTarget(client), entry,
                                                                  False))
            except SimulationStopped as exc:  # the lecturer ended it while its view was built
                self.lost(cid, str(exc))
                return
            log.info("client %s took its own tissue: session %s", cid, entry.id)
        finally:
            with self._lock:
                self._forking.discard(cid)

    def disconnect(self, client) -> None:
        self.classroom.tab_left(client.client_id)
        self.sessions.detach(client.client_id)
