"""sixd."""
