"""What a scene is made of (host side, and its device tables): shapes, materials and the
pair table, walls, the fixed-capacity particle state, and the :class:`Scene` that splits
into a static :class:`StepConfig` and traced :class:`SceneParams`."""
