"""The targets. Take a root object and a store's level (:class:`haarvol.stream.requests.LevelResult`);
give the work of showing it as the root's children (:class:`.base.Target`, found in :mod:`.registry`)."""
