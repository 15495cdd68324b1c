"""The trajectory generator: goals in, a stream of reference poses for the controller out."""
