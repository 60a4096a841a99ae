"""Stage 2, geometry: mesh operations, the base mesh, the landmark solvers (measurements ->
landmarks, mm) and the rig (landmarks -> meshes), gathered per base mesh in `engine.FaceEngine`."""
