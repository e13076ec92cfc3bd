"""Helpers shared by the tests (no fixtures: those stay in the folders' conftest.py).

cameras      ring_pose (viewmat, K) for the rasterizer; camera_at, ring_cameras, sphere_cameras
datasets     copy_scene, an editable copy of a synthetic dataset folder
gaussians    random_gaussians, seeded splat scenes
planes       exact depth, normal and texture images of planes (loss tests)
sphere       sphere_hits, exact rays against a sphere; SphereScene, a file-less training scene
eval_scenes  DTU- and TnT-like ground-truth folders, meshes, trajectories
fake_train   fake_pipeline, a stand-in train function for the evaluation suite
"""
