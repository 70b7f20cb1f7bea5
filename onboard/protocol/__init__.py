"""What crosses the network (keys, wire formats, messages, modes); imports config, core."""
