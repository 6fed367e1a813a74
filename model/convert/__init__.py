"""Converters from other releases' weight files into WorldDrive checkpoint directories."""
