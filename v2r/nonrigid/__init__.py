"""Non-rigid models: the linear-elastic volume model and elastic ICP, the SIREN displacement
field and its losses, and the registration's deformation inside the liver. Lengths in mm."""
