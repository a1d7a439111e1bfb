"""The browser viewer: an X_ITE page fed over a WebSocket (hanim-stream --view, hanim-view)."""
