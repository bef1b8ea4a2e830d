"""``irfix-lab`` sub-commands, one module each."""
