"""Headless Chromium (:mod:`.chromium`), the server's own screenshots
(:mod:`.capture`) and `tissue screenshot` (:mod:`.shots`)."""
