"""Scene decisions for 3-D applications (the Blender add-on), with no Blender in them:
takes a store's shapes, spacing and a view; gives levels, regions, bricks, stacks and ramps.

Everything the add-on decides that is not a call into ``bpy`` lives here, so it is
tested without Blender: where a level goes in a scene, which level a view needs (from
a view or camera matrix, a lens and a pixel count), the region of interest from an
object's bounding box, the memory budget and Blender's size limits, bricks for axes
longer than a GPU texture, file names that are never reused for other content, plane
stacks (which stack faces the view, where its planes go, texture atlases) and the
transfer function as a colour ramp with the opacity a volume or a plane stack needs.

Axes: haarvol is ``(z, y, x)`` with spacing ``(dz, dy, dx)``; scenes (Blender, USD,
OpenVDB) are ``x`` right, ``y`` back, ``z`` up. Functions named ``*_xyz`` take or
return scene order; everything else is haarvol order. The conversion happens here
and in :mod:`haarvol.io.exports.openvdb`, nowhere else.

The *frame* of a loaded volume is the OpenVDB grid's object space (see
:mod:`haarvol.io.exports.openvdb`): the centre of full-resolution voxel ``(z, y, x)`` is at
``(x dx, y dy, z dz)``, a level-``k`` voxel is ``2**k`` voxels large and centred on its
block, so every level's box starts at ``-spacing / 2``.
"""
