"""What a loaded volume becomes in the scene: the targets.

:mod:`.base` defines the interface (:class:`.base.Target`), :mod:`.registry` the registry
the add-on looks targets up in, :mod:`.volume` (a volume object) and :mod:`.planes`
(plane stacks) the targets the add-on ships. :mod:`.objects` (the root's frame and
children) and :mod:`.shading` (the transfer function as a node group) are what
targets share.
"""
