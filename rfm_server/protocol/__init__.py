"""The protocol (layer 3): the wire codec with its compiled schema checks, and the pure handlers
that turn a decoded request into a reply plus frame events. No zenoh import.
"""
