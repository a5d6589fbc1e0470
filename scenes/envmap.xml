<?xml version="1.0" encoding="utf-8"?>
<!--
  envmap: three spheres (diffuse white, glass int_ior 1.5, rough aluminium
  alpha 0.1) on a grey diffuse ground square, lit only by an environment map
  (scenes/textures/sky.exr, 64 x 32 lat-long: blue sky gradient, dark ground
  below the horizon, and a sun of radiance ~100 and 6 degree radius at 40
  degrees elevation giving the ground about as much light as the sky).
  Tests: photon emission from an infinite emitter (positions on a disk
  covering the scene, directions importance-sampled from the map), escaped
  paths that return environment radiance, and the glass sphere's sun caustic.
  Photon mapping wins on the sun caustic (L S S D E); the sky-lit diffuse
  surfaces are easy for a path tracer with next-event estimation, and a photon
  map wastes most environment photons that miss the small scene.
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited).
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="photonmapper"/>
    <default name="max_depth" value="64"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <string name="fov_axis" value="smaller"/>
        <float name="fov" value="40"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 1.6, 4.2" target="0, 0.35, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="textures/sky.exr"/>
    </emitter>

    <!-- Ground: 4 x 4, facing up -->
    <shape type="rectangle" id="ground">
        <transform name="to_world">
            <scale value="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.5, 0.5"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="diffuse-sphere">
        <point name="center" value="-0.9, 0.351, -0.3"/>
        <float name="radius" value="0.35"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.8, 0.8"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="glass-sphere">
        <point name="center" value="0, 0.451, 0.2"/>
        <float name="radius" value="0.45"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="metal-sphere">
        <point name="center" value="0.9, 0.351, -0.3"/>
        <float name="radius" value="0.35"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.1"/>
        </bsdf>
    </shape>
</scene>
