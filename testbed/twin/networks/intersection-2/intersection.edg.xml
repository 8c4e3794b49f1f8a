<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #2 edges. Main road (W-E): two lanes per direction at 40 km/h.
     Minor road (N-S): two approach lanes (left-turn lane + straight/right lane)
     and one exit lane at 30 km/h. Lane 0 of every edge is a 2.5 m sidewalk;
     cyclists ride in the right-most road lane. -->
<edges>
    <edge id="W2C" from="W" to="C" priority="3" numLanes="3" speed="11.11">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.25"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="3" numLanes="3" speed="11.11">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.25"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="3" numLanes="3" speed="11.11">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.25"/>
    </edge>
    <edge id="C2E" from="C" to="E" priority="3" numLanes="3" speed="11.11">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.25"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="2" numLanes="3" speed="8.33">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.0"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="2" numLanes="2" speed="8.33">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="2" numLanes="3" speed="8.33">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.25"/>
        <lane index="2" disallow="pedestrian" width="3.0"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="2" numLanes="2" speed="8.33">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.5"/>
    </edge>
</edges>
