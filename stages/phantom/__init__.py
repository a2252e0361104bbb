"""Synthetic short-axis ventricle phantoms with a stiff infarct (SPEC section 7)."""
