"""Playback of an optimized face: elastodynamics with sphere contact (``dynamics``), weight
tracks played through the result (``player``), the scene's playback plan (``play_scene``)
and the animation's files (``export``)."""
