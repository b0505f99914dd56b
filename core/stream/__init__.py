"""Progressive reading: takes a store and a request (level, region, camera), gives the
region level by level, coarse to fine, in bounded ``step()`` units."""
