"""Scenes with exact depth: the scene model and its JSON, textures, presets, rays, primitives and
the renderer."""
