"""Scenes: the scene file (``scene_file``: skin, targets, flesh, node rules, material), the
flesh mesher (``flesh_mesh`` with ``flesh_region``, ``surface_distance``, ``isosurface``,
``tet_quality``), stored flesh meshes (``shipped_mesh``), OBJ files (``obj_io``) and a
small analytic test scene (``analytic_scene``)."""
