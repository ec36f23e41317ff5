"""The HTTP and WebSocket API by audience: operators, vehicles, auditors, the stream."""
