"""Shared home of the DACM grid services: config, schemas, keys, geodesy, zenoh session."""
