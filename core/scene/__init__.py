"""Scene decisions for 3-D applications (the Blender add-on), with no Blender in them:
takes a store's shapes, spacing and a view; gives levels, regions, bricks, stacks and ramps."""
