"""FMI 3.0 export of the component models; exported FMUs are written beside this file."""
