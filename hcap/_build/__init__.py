"""Tools used by the scripts that rebuild the shipped default models from their sources."""
