"""The offline pipeline, on top of the services and the simulated world: datasets, SLAM annotation,
training, evaluation, export, navigation episodes and their mapping methods, missions, the live
comparison and the demo."""
