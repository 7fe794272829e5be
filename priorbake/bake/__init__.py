"""How a bake proceeds: the pipeline over a scene's views, and alignment to scene units."""
