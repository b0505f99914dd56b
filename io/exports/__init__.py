"""Scene exports: takes levels of a store, gives OpenVDB grids, USD stages, image stacks
and slices, pyvista meshes."""
