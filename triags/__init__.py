"""triags: surface meshes from posed photographs with RaDe-GS Gaussian splatting and TriaGS
multi-view triangulation consistency."""

__version__ = "0.1.0"
