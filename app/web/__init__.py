"""The HTTP side: the gateway (:mod:`.gateway`: tokens, Host, Origin, owners), the
viewer's websocket proxy (:mod:`.proxy`), per-address connection bounds
(:mod:`.connections`), forwarding to worker processes (:mod:`.forwarding`), the
request context (:mod:`.context`) and the REST API (:mod:`.api`)."""
