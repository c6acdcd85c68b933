"""irmpc services: the bus, the sim/arm/irm/mpc/recorder services, launch and the command line."""
