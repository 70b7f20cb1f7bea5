"""Harness for whole flights: stacks, netns, flight driver, demo, campaign, benches."""
