"""Data for training and testing: the AIST layout, synthetic music and dancers, the extracted store."""
