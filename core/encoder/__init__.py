"""The encoder: takes a source and a store location, gives a complete store, brick by
brick (serially or on Dask), resumable from its journal."""
