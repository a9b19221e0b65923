"""The programs of ``rfm``: vehicle, monitor, display, demo, study and the ``rfm`` command.

Each imports the client library (``clients``) and the server packages, never another program.
"""
