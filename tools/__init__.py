"""The instruments wing (installs as ``tissue_tools``): what measures or tests the product.

``tissue bench`` (:mod:`tissue_tools.bench`), ``tissue accuracy`` (:mod:`tissue_tools.accuracy`),
``tissue load`` / ``tissue soak`` (:mod:`tissue_tools.load`, :mod:`tissue_tools.soak`, with the
websocket client :mod:`tissue_tools.viser_client`), the conditioning measurement
(:mod:`tissue_tools.conditioning`) and the viewer demo / browser-test fixtures
(:mod:`tissue_tools.viewer_demo`). Installed by the ``tools`` extra
(``pip install 'tissue-sim[tools]'``). It may import ``tissue`` and ``tissue_app``; neither
imports it (``tissue_app.cli`` dispatches to it lazily).
"""
