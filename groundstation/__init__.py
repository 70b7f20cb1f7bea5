"""The ground station: commands, monitor, record, report, plots, live view, certs; never sitl."""
