"""Scene writers: export a ``pipeline.scene.Scene`` into other tools' layouts."""
