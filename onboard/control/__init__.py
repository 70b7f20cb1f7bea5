"""Sans-IO decisions (agents, exchange, mission, supervisor); imports config, core, protocol."""
