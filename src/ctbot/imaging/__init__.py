"""CT imaging: the slice object, DICOM reading, the simulator, sub-pixel spot detection."""
