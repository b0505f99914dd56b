"""The store: takes keys and bytes (a folder, fsspec or HTTP), gives validated metadata
and verified, decoded chunks; also serves and verifies stores."""
