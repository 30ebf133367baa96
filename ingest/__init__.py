"""Reading test-cell recordings: MCAP, protobuf, the CAN DBC and automation messages.

No physics lives here; this package yields plain arrays and tables.
"""
