"""The GNSS bridge process (VVE live): a real receiver's fixes to the ECU and the world."""
