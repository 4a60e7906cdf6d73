"""The tether wire protocol: typed JSON-RPC 2.0 messages, NDJSON framing, the asyncio client and tetherctl."""
