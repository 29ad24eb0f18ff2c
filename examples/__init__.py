"""Code written as an outside user of the framework would write it (run by tests/)."""
