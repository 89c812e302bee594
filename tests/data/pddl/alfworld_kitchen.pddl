; A small ALFWorld-style problem written for the engine's tests (the alfworld wheel ships
; the domain only): cool an apple from the countertop in the fridge, then put it back.
(define (problem cool_apple)
  (:domain alfred)
  (:objects
    agent1 - agent
    loc_start loc_counter loc_fridge - location
    countertop1 fridge1 - receptacle
    apple1 knife1 - object
    CounterTopType FridgeType SinkBasinType MicrowaveType - rtype
    AppleType KnifeType ButterKnifeType - otype)
  (:init
    (atLocation agent1 loc_start)
    (receptacleAtLocation countertop1 loc_counter)
    (receptacleAtLocation fridge1 loc_fridge)
    (receptacleType countertop1 CounterTopType)
    (receptacleType fridge1 FridgeType)
    (objectType apple1 AppleType)
    (objectType knife1 KnifeType)
    (inReceptacle apple1 countertop1)
    (inReceptacle knife1 countertop1)
    (objectAtLocation apple1 loc_counter)
    (objectAtLocation knife1 loc_counter)
    (openable fridge1)
    (pickupable apple1)
    (pickupable knife1)
    (coolable apple1)
    (canContain CounterTopType AppleType)
    (canContain FridgeType AppleType)
    (= (total-cost) 0))
  (:goal (and (isCool apple1) (inReceptacle apple1 countertop1)))
  (:metric minimize (total-cost)))
