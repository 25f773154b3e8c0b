"""Offline half: layout + preset -> versioned EFILN bundle."""
