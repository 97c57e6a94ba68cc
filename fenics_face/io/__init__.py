"""Files: atomic writes (``atomic_files``), the optimization result on disk
(``result_files``), the reports of a run (``report``: Table 1, error maps, error against
time), the health report of a fitted state (``health``) and the mesh outputs of a scene
(``mesh_report``)."""
