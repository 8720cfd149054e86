"""rnnctl: robust recurrent-neural-network compensation for biped trajectory control."""
from .biped import BipedModel
from .compensator import RNNCompensator
from .plant import BipedPlant, plant_step

__all__ = ["BipedModel", "BipedPlant", "RNNCompensator", "plant_step"]
__version__ = "0.1.0"
