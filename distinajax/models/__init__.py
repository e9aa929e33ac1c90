"""Flax (linen) modules: backbone, FPN, heads and the full DistinaNet."""

from distinajax.models.distinanet import DistinaNet, build_model, init_variables

__all__ = ["DistinaNet", "build_model", "init_variables"]
