"""The viser surgical console: `rvc console` (server.py: panels, scene, feed; controller.py: the loop thread)."""
