<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #1 edges: one road lane per direction at 20 km/h (school zone),
     lane 0 of every edge is a 2 m sidewalk. Cyclists share the road lane.
     C2E (the exit of the south approach's right turn) has a 5.2 m kerbside
     lane: parents stop there to drop children off, and passing drivers swerve
     around the stopped car inside the lane (sublane model). -->
<edges>
    <edge id="W2C" from="W" to="C" priority="2" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="2" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="2" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="C2E" from="C" to="E" priority="2" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="5.2"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="1" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="1" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="1" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="1" numLanes="2" speed="5.56">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
</edges>
