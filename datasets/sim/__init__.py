"""The event-camera simulator: camera motion, scene textures, rendering along each pixel's
ray and the event generation (threshold crossings, noise), assembled in :mod:`.simulator`."""
