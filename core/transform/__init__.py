"""The transform stage: takes a volume (numpy array) and a shape plan, gives the Haar
hierarchy (approximation + details per level) and its exact inverse."""
