<?xml version="1.0" encoding="UTF-8"?>
<!-- Intersection #1 connections: every approach may go straight, left and right
     (no U-turns); zebra crossings (priority="1": drivers must yield) on all four arms. -->
<connections>
    <connection from="W2C" to="C2E" fromLane="1" toLane="1"/>
    <connection from="W2C" to="C2N" fromLane="1" toLane="1"/>
    <connection from="W2C" to="C2S" fromLane="1" toLane="1"/>
    <connection from="E2C" to="C2W" fromLane="1" toLane="1"/>
    <connection from="E2C" to="C2N" fromLane="1" toLane="1"/>
    <connection from="E2C" to="C2S" fromLane="1" toLane="1"/>
    <connection from="N2C" to="C2S" fromLane="1" toLane="1"/>
    <connection from="N2C" to="C2E" fromLane="1" toLane="1"/>
    <connection from="N2C" to="C2W" fromLane="1" toLane="1"/>
    <connection from="S2C" to="C2N" fromLane="1" toLane="1"/>
    <connection from="S2C" to="C2E" fromLane="1" toLane="1"/>
    <connection from="S2C" to="C2W" fromLane="1" toLane="1"/>

    <crossing node="C" edges="N2C C2N" priority="1" width="3.0"/>
    <crossing node="C" edges="E2C C2E" priority="1" width="3.0"/>
    <crossing node="C" edges="S2C C2S" priority="1" width="3.0"/>
    <crossing node="C" edges="W2C C2W" priority="1" width="3.0"/>
</connections>
