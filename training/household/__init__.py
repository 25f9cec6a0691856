"""VIAS on household task planning: a VirtualHome-style text world, Template-DQN agents, experiments."""
