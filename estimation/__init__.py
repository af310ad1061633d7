"""estimation — joint state from noisy, late and missing sensor readings. Imports numpy and filterpy only."""
