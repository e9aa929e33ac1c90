"""distinajax: DistinaNet (RetinaNet with a per-object distance head) in JAX/Flax."""

__version__ = "0.1.0"
