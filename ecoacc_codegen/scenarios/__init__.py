"""Scenarios a real ACC must survive: cut-ins, cut-outs, braking, dropouts, noise and delays."""
