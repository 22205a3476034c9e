"""The diffusion planner: EDM preconditioning, loss and samplers (edm.py) and the 3D U-Net (unet.py)."""
