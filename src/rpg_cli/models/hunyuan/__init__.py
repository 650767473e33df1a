"""Hunyuan3D-2.1 shape model, re-implemented: ShapeVAE, HunYuanDiTPlain (`ShapeDiT`), the DINOv2
conditioner with the multi-view Plücker extension, and one loader for official and rpg-tiny folders."""
