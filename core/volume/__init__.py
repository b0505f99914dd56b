"""Lazy volumes: takes files through a paged, budgeted page cache, gives ``(z, y, x[, c])``
boxes on demand (the :class:`VolumeSource` protocol), slab-wise statistics and conversion."""
